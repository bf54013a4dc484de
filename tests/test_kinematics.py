"""Forward/inverse kinematics of the two-axis arm (encbilat.plant.kinematics)."""

from __future__ import annotations

import doctest
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from encbilat.errors import ConfigError
from encbilat.plant import kinematics
from encbilat.plant.kinematics import (
    PITCH_RANGE_RAD,
    YAW_RANGE_RAD,
    ArmGeometry,
    clamp_joints,
    forward,
    inverse,
)

yaws = st.floats(YAW_RANGE_RAD[0], YAW_RANGE_RAD[1])
pitches = st.floats(PITCH_RANGE_RAD[0], PITCH_RANGE_RAD[1])


def test_forward_reference_points():
    g = ArmGeometry()
    np.testing.assert_allclose(forward(0.0, 0.0), [g.link_length, 0.0, g.column_height])
    np.testing.assert_allclose(
        forward(math.pi / 2, 0.0), [0.0, g.link_length, g.column_height], atol=1e-15
    )
    np.testing.assert_allclose(
        forward(0.0, math.pi / 2), [0.0, 0.0, g.column_height + g.link_length], atol=1e-15
    )
    # Pitch raises the link from horizontal: 30° up at yaw 0.
    np.testing.assert_allclose(
        forward(0.0, math.radians(30)), [0.3 * math.cos(math.radians(30)), 0.0, 0.15 + 0.15]
    )


@settings(max_examples=200, deadline=None)
@given(yaws, pitches)
def test_round_trip_inside_range(yaw, pitch):
    y2, p2 = inverse(forward(yaw, pitch))
    assert y2 == pytest.approx(yaw, abs=1e-9)
    assert p2 == pytest.approx(pitch, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(yaws, pitches, st.floats(0.2, 5.0))
def test_inverse_ignores_distance_along_the_link(yaw, pitch, stretch):
    """A target beyond/short of the reachable sphere maps to the same direction."""
    g = ArmGeometry()
    shoulder = np.array([0.0, 0.0, g.column_height])
    p = shoulder + stretch * (forward(yaw, pitch) - shoulder)
    y2, p2 = inverse(p)
    assert y2 == pytest.approx(yaw, abs=1e-9)
    assert p2 == pytest.approx(pitch, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_inverse_always_in_joint_range(x, y, z):
    yaw, pitch = inverse([x, y, z])
    assert YAW_RANGE_RAD[0] <= yaw <= YAW_RANGE_RAD[1]
    assert PITCH_RANGE_RAD[0] <= pitch <= PITCH_RANGE_RAD[1]


@pytest.mark.parametrize(
    ("target", "expected_deg"),
    [
        ([-0.3, 0.0001, 0.15], (120.0, 10.0)),  # behind, just left: yaw clamps to +120
        ([-0.3, -0.0001, 0.15], (-120.0, 10.0)),  # behind, just right: −120
        ([0.3, 0.0, -1.0], (0.0, 10.0)),  # far below: pitch clamps to 10°
        ([0.01, 0.0, 2.0], (0.0, 80.0)),  # almost straight up: 80°
        ([0.0, 0.0, 0.15], (0.0, 10.0)),  # at the shoulder: no direction
    ],
    ids=["behind-left", "behind-right", "below", "above", "shoulder"],
)
def test_inverse_clamps_unreachable_targets(target, expected_deg):
    yaw, pitch = inverse(target)
    assert math.degrees(yaw) == pytest.approx(expected_deg[0], abs=1e-6)
    assert math.degrees(pitch) == pytest.approx(expected_deg[1], abs=1e-6)


def test_inverse_closest_point_when_yaw_inside_range():
    """For an in-range azimuth the result is the nearest point of the sphere patch."""
    rng = np.random.default_rng(1)
    g = ArmGeometry()
    grid_y = np.linspace(*g.yaw_range, 241)
    grid_p = np.linspace(*g.pitch_range, 141)
    pts = np.array([forward(a, b) for a in grid_y[::4] for b in grid_p[::4]])
    for _ in range(20):
        target = np.array([rng.uniform(0.05, 0.5), rng.uniform(-0.4, 0.4), rng.uniform(0, 0.6)])
        best = np.min(np.linalg.norm(pts - target, axis=1))
        got = np.linalg.norm(forward(*inverse(target)) - target)
        assert got <= best + 1e-12


def test_custom_geometry_round_trip():
    g = ArmGeometry(column_height=0.2, link_length=0.5)
    yaw, pitch = 0.7, 0.5
    np.testing.assert_allclose(inverse(forward(yaw, pitch, g), g), (yaw, pitch), atol=1e-12)


def test_clamp_joints():
    assert clamp_joints(0.1, 0.5) == (0.1, 0.5)
    assert clamp_joints(-5.0, 5.0) == (YAW_RANGE_RAD[0], PITCH_RANGE_RAD[1])


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: forward(float("nan"), 0.2), "yaw must be a finite"),
        (lambda: forward(0.0, float("inf")), "pitch must be a finite"),
        (lambda: inverse([0.1, 0.2]), r"three finite coordinates.*shape \(2,\)"),
        (lambda: inverse([0.1, float("nan"), 0.2]), "three finite coordinates"),
        (lambda: clamp_joints(float("nan"), 0.2), "yaw must be a finite"),
        (lambda: ArmGeometry(link_length=0.0), "link_length must be a finite length > 0"),
        (lambda: ArmGeometry(column_height=-1.0), "column_height"),
        (lambda: ArmGeometry(pitch_range=(1.0, 0.0)), "pitch_range must be finite"),
    ],
    ids=["nan-yaw", "inf-pitch", "short-xyz", "nan-xyz", "clamp-nan", "L0", "h<0", "range"],
)
def test_bad_input(call, match):
    with pytest.raises(ConfigError, match=match):
        call()
    with pytest.raises(ValueError):  # ConfigError is also a ValueError
        call()


def test_doctests():
    result = doctest.testmod(kinematics)
    assert result.attempted > 0
    assert result.failed == 0
