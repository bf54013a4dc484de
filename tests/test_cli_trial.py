"""``encbilat trial`` end to end, as a subprocess (exit codes, JSON, CSV, errors)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
JSON_KEYS = {
    "tracking_error_max_deg", "tracking_error_rms_deg", "free_tau_f_max_nm",
    "contact_force_residual_max_nm", "sink_deg", "compute_ms_mean", "compute_ms_p99",
    "quantization_error_max_a", "deadline_misses",
}  # fmt: skip
CSV_HEADER = [
    "t", "theta_l_yaw", "theta_f_yaw", "theta_l_pitch", "theta_f_pitch",
    "tau_l_yaw", "tau_f_yaw", "tau_l_pitch", "tau_f_pitch",
    "i_l_yaw", "i_f_yaw", "i_l_pitch", "i_f_pitch",
    "delta_l_yaw", "delta_f_yaw", "delta_l_pitch", "delta_f_pitch",
    "compute_ms_l", "compute_ms_f",
]  # fmt: skip


def _trial(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    # stdout/stderr are pipes here, so the progress bar must stay off by itself
    return subprocess.run(
        [sys.executable, "-m", "encbilat.cli", "trial", *args],
        capture_output=True, text=True, cwd=ROOT, timeout=timeout,
    )  # fmt: skip


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array([[float(v) for v in r] for r in rows[1:]])


@pytest.fixture(scope="module")
def encrypted_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run.csv"
    proc = _trial("--scenario", "free-motion", "--mode", "encrypted", "--group", "safe-128",
                  "--duration", "0.5", "--json", "--out", str(out))  # fmt: skip
    return proc, out


def test_json_prints_one_object_with_the_metric_keys(encrypted_run):
    proc, _ = encrypted_run
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1
    m = json.loads(lines[0])
    assert isinstance(m, dict) and JSON_KEYS <= set(m)
    assert set(m["tracking_error_max_deg"]) == {"yaw", "pitch"}
    assert set(m["tracking_error_rms_deg"]) == {"yaw", "pitch"}
    assert m["tracking_error_max_deg"]["yaw"] <= 1.0
    assert m["tracking_error_max_deg"]["pitch"] <= 2.0
    assert m["deadline_misses"] == 0 and m["sink_deg"] == 0.0
    assert m["contact_force_residual_max_nm"] is None  # free motion: no contact
    assert 0.0 < m["quantization_error_max_a"] < 1e-12
    assert m["compute_ms_mean"]["leader"] > 0 and m["compute_ms_p99"]["follower"] > 0
    assert m["steps"] == 25


def test_no_progress_bar_when_piped_and_insecure_group_flagged(encrypted_run):
    proc, _ = encrypted_run
    assert "\r" not in proc.stderr and "%" not in proc.stderr and "[#" not in proc.stderr
    assert "NOT secure" in proc.stderr  # safe-128 is a demonstration group
    assert "Traceback" not in proc.stderr


def test_out_csv_header_and_one_row_per_step(encrypted_run):
    _, out = encrypted_run
    header, data = _read_csv(out)
    assert header[: len(CSV_HEADER)] == CSV_HEADER
    assert len(header) > len(CSV_HEADER)  # extras follow
    assert data.shape == (25, len(header))
    t = data[:, 0]
    np.testing.assert_allclose(t, np.arange(25) * 0.02)
    deltas = data[:, header.index("delta_l_yaw")]
    assert np.all(np.isfinite(deltas)) and np.max(np.abs(deltas)) < 1e-12


def test_seed_defaults_to_zero_and_runs_are_identical(tmp_path):
    common = ["--scenario", "soft-contact", "--mode", "plain", "--duration", "1.5",
              "--set", "hand_noise_nm=0.02", "--quiet"]  # fmt: skip
    paths = {}
    for name, extra in (("default", []), ("again", []), ("seed0", ["--seed", "0"]),
                        ("seed1", ["--seed", "1"])):  # fmt: skip
        paths[name] = tmp_path / f"{name}.csv"
        proc = _trial(*common, *extra, "--out", str(paths[name]))
        assert proc.returncode == 0, proc.stderr
    header, ref = _read_csv(paths["default"])
    keep = [i for i, c in enumerate(header) if not c.startswith(("compute_ms", "jitter"))]
    for name in ("again", "seed0"):
        h, data = _read_csv(paths[name])
        assert h == header
        np.testing.assert_array_equal(data[:, keep], ref[:, keep])
    _, other = _read_csv(paths["seed1"])  # the seed really drives the tremor
    assert not np.array_equal(other[:, keep], ref[:, keep])


@pytest.mark.parametrize(
    "args, expect",
    [
        (["--scenario", "hard-contact", "--set", "block_stiffness=-5"], "block_stiffness"),
        (["--scenario", "free-motion", "--period-ms", "0"], "period_s"),
        (["--scenario", "moon-walk"], "invalid choice: 'moon-walk'"),
        (["--scenario", "free-motion", "--group", "safe-128", "--gamma-c", "1e30"],
         "overflow risk"),
        (["--scenario", "free-motion", "--set", "no_such_field=1"], "unknown scenario field"),
        (["--scenario", "free-motion", "--set", "novalue"], "KEY=VALUE"),
    ],
)
def test_bad_parameters_exit_nonzero_with_a_clear_message(args, expect):
    proc = _trial(*args, "--duration", "0.2", "--json")
    assert proc.returncode != 0
    assert expect in proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout.strip() == ""  # nothing ran, nothing printed as a result


def test_help_works():
    proc = _trial("--help")
    assert proc.returncode == 0
    assert proc.stdout.startswith("usage: encbilat trial")
    for opt in ("--scenario", "--mode", "--group", "--period-ms", "--seed", "--out", "--json"):
        assert opt in proc.stdout


def test_short_ffdhe2048_run(tmp_path):
    out = tmp_path / "ff.csv"
    proc = _trial("--scenario", "free-motion", "--duration", "0.2", "--json", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "NOT secure" not in proc.stderr  # the default group is the secure ffdhe2048
    m = json.loads(proc.stdout)
    assert m["steps"] == 10
    assert 0.0 < m["quantization_error_max_a"] < 1e-12
    header, data = _read_csv(out)
    assert data.shape[0] == 10 and header[: len(CSV_HEADER)] == CSV_HEADER
