"""``encbilat ident``: identification from the command line, and using its model."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from encbilat.plant.nonlinear import CableFrictionModel, GravityFrictionModel
from encbilat.trial.fhat import load_f_models


def _cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "encbilat.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_ident_writes_a_model_the_trial_can_use(tmp_path: Path) -> None:
    model = tmp_path / "model.json"
    figs = tmp_path / "figs"
    proc = _cli("ident", "--out", str(model), "--plot", str(figs), "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert set(summary["models"]) == {"yaw", "pitch"}
    for axis in ("yaw", "pitch"):
        res = summary["residuals"][axis]
        assert all(0 <= v < 5e-3 for v in res.values()), res  # Nm, a good fit
    models = load_f_models(model)
    assert isinstance(models["yaw"], CableFrictionModel)
    assert isinstance(models["pitch"], GravityFrictionModel)
    for name in ("ident_yaw.png", "ident_pitch.png"):
        data = (figs / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000

    proc = _cli("trial", "--scenario", "free-motion", "--mode", "plain", "--duration", "2",
                "--f-model", str(model), "--json")
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout)
    assert metrics["tracking_error_max_deg"]["yaw"] < 1.0


def test_trial_rejects_an_unknown_f_model(tmp_path: Path) -> None:
    proc = _cli("trial", "--scenario", "free-motion", "--mode", "plain", "--duration", "1",
                "--f-model", str(tmp_path / "missing.json"))
    assert proc.returncode == 2
    assert "f_model" in proc.stderr and "Traceback" not in proc.stderr
