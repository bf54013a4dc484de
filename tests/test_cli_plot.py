"""``encbilat plot``: the seed's PNG figure set from a trial CSV, and bad CSVs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from encbilat.trial import TrialConfig, run_trial
from encbilat.trial.plot import FIGURES

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _plot(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "encbilat.cli", "plot", *args],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip


@pytest.fixture(scope="module")
def csvs(tmp_path_factory):
    d = tmp_path_factory.mktemp("plot")
    enc = d / "enc.csv"
    run_trial(TrialConfig(scenario="hard-contact", mode="encrypted", group="safe-128",
                          duration_s=3.0)).record.to_csv(enc)  # fmt: skip
    plain = d / "plain.csv"
    run_trial(TrialConfig(scenario="free-motion", duration_s=1.0)).record.to_csv(plain)
    return {"encrypted": enc, "plain": plain}


@pytest.mark.parametrize("kind", ["encrypted", "plain"])
def test_plot_writes_the_png_set(csvs, tmp_path, kind):
    out = tmp_path / "figs" / kind  # created by the command
    proc = _plot(str(csvs[kind]), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    written = {Path(line).name for line in proc.stdout.split()}
    expected = {f"{stem}.png" for stem in FIGURES}
    assert written == expected and len(expected) == 9
    for name in expected:
        path = out / name
        assert path.is_file()
        data = path.read_bytes()
        assert data[:8] == PNG_MAGIC
        assert len(data) > 10_000  # a drawn figure, not an empty canvas
    assert sorted(p.name for p in out.iterdir()) == sorted(expected)


def _write(path: Path, text: str | bytes) -> Path:
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


@pytest.mark.parametrize(
    "content, expect",
    [
        ("a,b\n1,2\n", "lacks columns"),
        ("", "lacks columns"),
        (None, "no data rows"),  # header only
        ("non-numeric", "not a numeric trial CSV"),
        (b"\xff\xfe\x00garbage", "not a text CSV"),
        ("missing", "cannot read"),
    ],
)
def test_bad_csv_gives_a_clear_error(csvs, tmp_path, content, expect):
    header = csvs["plain"].read_text().splitlines()[0]
    path = tmp_path / "bad.csv"
    if content is None:
        _write(path, header + "\n")
    elif content == "non-numeric":
        n = len(header.split(","))
        _write(path, header + "\n" + ",".join(["1"] * (n - 1) + ["oops"]) + "\n")
    elif content == "missing":
        path = tmp_path / "does-not-exist.csv"
    else:
        _write(path, content)
    out = tmp_path / "figs"
    proc = _plot(str(path), "--out", str(out))
    assert proc.returncode != 0
    assert "encbilat plot: error:" in proc.stderr and expect in proc.stderr
    assert str(path) in proc.stderr  # names the file
    assert "Traceback" not in proc.stderr and "Warning" not in proc.stderr
    assert not out.exists() or not any(out.iterdir())


def test_plot_help_and_missing_out():
    ok = _plot("--help")
    assert ok.returncode == 0 and ok.stdout.startswith("usage: encbilat plot")
    bad = _plot("x.csv")
    assert bad.returncode != 0 and "--out" in bad.stderr and "Traceback" not in bad.stderr
