"""f̂ models from a JSON file: over the arm's joint names, with clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from encbilat.errors import ConfigError
from encbilat.plant.nonlinear import TRUE_F_PITCH, TRUE_F_YAW, ZERO_F
from encbilat.plant.presets import resolve_arm
from encbilat.trial.fhat import load_f_models, resolve_f_models, save_f_models


def test_three_joint_file_round_trip(tmp_path: Path) -> None:
    arm = resolve_arm("three-joint")
    models = {arm.names[0]: TRUE_F_YAW, arm.names[1]: TRUE_F_PITCH, arm.names[2]: ZERO_F}
    p = tmp_path / "f.json"
    save_f_models(models, p)
    got = resolve_f_models(str(p), arm)
    assert list(got) == list(arm.names) and got == models


def test_unknown_joint_is_named(tmp_path: Path) -> None:
    p = tmp_path / "f.json"
    p.write_text(json.dumps({"yaw": TRUE_F_YAW.to_dict(), "pitch": TRUE_F_PITCH.to_dict(),
                             "wrist": ZERO_F.to_dict()}))
    with pytest.raises(ConfigError, match=r"'wrist'.*does not have.*\['yaw', 'pitch'\]"):
        load_f_models(p)


def test_missing_joint_is_named(tmp_path: Path) -> None:
    arm = resolve_arm("three-joint")
    p = tmp_path / "f.json"
    save_f_models({"yaw": TRUE_F_YAW, "shoulder": TRUE_F_PITCH}, p)
    with pytest.raises(ConfigError, match=r"no model for joint\(s\) \['elbow'\]"):
        resolve_f_models(str(p), arm)


def test_bad_model_names_its_joint(tmp_path: Path) -> None:
    p = tmp_path / "f.json"
    p.write_text(json.dumps({"yaw": TRUE_F_YAW.to_dict(), "pitch": {"form": "spline"}}))
    with pytest.raises(ConfigError, match=r"joint 'pitch' is invalid.*unknown form"):
        load_f_models(p)
    p.write_text(json.dumps([1, 2]))
    with pytest.raises(ConfigError, match="must hold an object"):
        load_f_models(p)
