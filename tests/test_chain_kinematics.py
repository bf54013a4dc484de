"""Kinematics as joint data: JointKinematics on each Joint, the generic chain_forward /
chain_inverse, and their agreement with the seed's analytic forward/inverse."""

from __future__ import annotations

import doctest
import math

import numpy as np
import pytest

from encbilat.errors import ConfigError
from encbilat.plant import kinematics
from encbilat.plant.arm import DEFAULT_ARM, JointKinematics
from encbilat.plant.kinematics import chain_forward, chain_inverse, forward, inverse
from encbilat.plant.presets import ELBOW_JOINT, THREE_JOINT_ARM, arm_from_dict, arm_to_dict


def test_doctests() -> None:
    assert doctest.testmod(kinematics).failed == 0


def test_seed_defaults_reproduce_the_column_and_link() -> None:
    yaw, pitch = DEFAULT_ARM.kinematics
    assert (yaw.axis, yaw.origin) == ("z", (0.0, 0.0, 0.0))
    assert (pitch.axis, pitch.sign, pitch.origin) == ("pitch", 1.0, (0.0, 0.0, 0.15))
    assert DEFAULT_ARM.tool == (0.3, 0.0, 0.0)


def test_chain_forward_equals_the_analytic_forward_for_the_seed() -> None:
    rng = np.random.default_rng(0)
    for th in rng.uniform([-3.0, -1.5], [3.0, 1.5], size=(200, 2)):
        pose = chain_forward(DEFAULT_ARM, th)
        np.testing.assert_allclose(pose.tip, forward(*th), atol=1e-15)
        np.testing.assert_allclose(pose.origins[1], [0.0, 0.0, 0.15], atol=1e-15)


def test_chain_inverse_agrees_with_the_analytic_inverse_for_the_seed() -> None:
    rng = np.random.default_rng(1)
    # reachable points: the exact angles back
    for th in rng.uniform([-2.0, 0.18], [2.0, 1.39], size=(200, 2)):
        got = chain_inverse(DEFAULT_ARM, forward(*th), [0.0, 0.7])
        np.testing.assert_allclose(got, th, atol=1e-9)
    # any point (out of reach, behind, outside the range): the analytic closest point
    for x in rng.uniform(-0.6, 0.6, size=(300, 3)) + np.array([0.0, 0.0, 0.15]):
        want = np.array(inverse(x))
        got = chain_inverse(DEFAULT_ARM, x, rng.uniform([-2.0, 0.2], [2.0, 1.3]))
        np.testing.assert_allclose(got, want, atol=1e-6)


def test_three_joint_chain_elbow_convention_and_inverse() -> None:
    arm = THREE_JOINT_ARM
    # shoulder horizontal, elbow 90°: the forearm hangs straight down from the upper arm
    pose = chain_forward(arm, [0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(pose.origins[2], [0.3, 0.0, 0.15], atol=1e-15)
    np.testing.assert_allclose(pose.tip, [0.3, 0.0, 0.15 - 0.25], atol=1e-15)
    # elbow 0: the forearm extends the upper arm
    np.testing.assert_allclose(chain_forward(arm, [0.0, 0.0, 0.0]).tip, [0.55, 0.0, 0.15],
                               atol=1e-15)
    rng = np.random.default_rng(2)
    lo = [j.physics.theta_min for j in arm.joints]
    hi = [j.physics.theta_max for j in arm.joints]
    for th in rng.uniform(lo, hi, size=(50, 3)):
        target = chain_forward(arm, th).tip
        got = chain_inverse(arm, target, th + rng.normal(0.0, 0.1, 3))
        assert np.all(got >= np.array(lo) - 1e-15) and np.all(got <= np.array(hi) + 1e-15)
        np.testing.assert_allclose(chain_forward(arm, got).tip, target, atol=1e-7)
    # an unreachable target: angles stay inside every joint's range
    far = chain_inverse(arm, [0.0, 0.0, -5.0], [0.0, 0.7, 1.0])
    assert np.all(far >= np.array(lo)) and np.all(far <= np.array(hi))


def test_chain_arguments_are_validated() -> None:
    with pytest.raises(ConfigError, match="expected 2 finite angles"):
        chain_forward(DEFAULT_ARM, [0.0, 0.1, 0.2])
    with pytest.raises(ConfigError, match="finite"):
        chain_forward(DEFAULT_ARM, [0.0, math.nan])
    with pytest.raises(ConfigError, match="xyz"):
        chain_inverse(DEFAULT_ARM, [0.0, 1.0])
    with pytest.raises(ConfigError, match="thetas0"):
        chain_inverse(DEFAULT_ARM, [0.3, 0.0, 0.15], [0.0])


def test_kinematics_travel_in_arm_dicts_and_old_dicts_still_load() -> None:
    d = arm_to_dict(THREE_JOINT_ARM)
    assert d["joints"][2]["kinematics"] == {"axis": "pitch", "sign": -1.0,
                                            "origin": [0.3, 0.0, 0.0]}
    assert d["tool"] == [0.25, 0.0, 0.0]
    assert arm_from_dict(d) == THREE_JOINT_ARM
    for j in d["joints"]:  # a dict written before joints had kinematics
        del j["kinematics"]
    del d["tool"]
    assert arm_from_dict(d) == THREE_JOINT_ARM
    seed = arm_to_dict(DEFAULT_ARM)
    for j in seed["joints"]:
        del j["kinematics"]
    del seed["tool"]
    assert arm_from_dict(seed).kinematics == DEFAULT_ARM.kinematics
    # a joint no preset knows gets the default of its place
    custom = arm_to_dict(DEFAULT_ARM.with_joint(ELBOW_JOINT.__class__(
        "wrist", ELBOW_JOINT.physics, ELBOW_JOINT.controller)))
    assert custom["joints"][2]["kinematics"] is None
    assert arm_from_dict(custom).kinematics[2] == JointKinematics("pitch", origin=(0.3, 0, 0))


@pytest.mark.parametrize(("field", "value", "match"), [
    ("axis", "x", r"arm.joints\[1\].kinematics.axis"),
    ("sign", 2, r"arm.joints\[1\].kinematics.sign"),
    ("origin", [0.0, 1.0], r"arm.joints\[1\].kinematics.origin"),
    ("origin", [0.0, math.inf, 0.0], r"arm.joints\[1\].kinematics.origin"),
    ("bogus", 1, r"arm.joints\[1\].kinematics: unknown field"),
])
def test_bad_kinematics_name_the_field(field: str, value: object, match: str) -> None:
    d = arm_to_dict(DEFAULT_ARM)
    d["joints"][1]["kinematics"][field] = value
    with pytest.raises(ConfigError, match=match):
        arm_from_dict(d)
    d = arm_to_dict(DEFAULT_ARM)
    d["tool"] = [0.3, "x", 0.0]
    with pytest.raises(ConfigError, match="tool"):
        arm_from_dict(d)
