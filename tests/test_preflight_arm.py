"""The real-time preflight times every joint of the run's arm, not a fixed two."""

from __future__ import annotations

import pytest

from encbilat.errors import ConfigError
from encbilat.plant.presets import resolve_arm
from server.preflight import clear_cache, estimate, measure_ms


def test_preflight_of_a_three_joint_arm() -> None:
    clear_cache()
    names = list(resolve_arm("three-joint").names)
    assert len(names) == 3
    est = estimate(mode="plain", group=None, period_s=0.01, arm="three-joint", periods=4)
    assert est["joints"] == names and est["arm"] == resolve_arm("three-joint").name
    assert est["feasible"] and est["cached"] is False
    seed = estimate(mode="plain", group=None, period_s=0.01, periods=4)
    assert seed["joints"] == ["yaw", "pitch"]  # another cache entry, not the 3-joint one
    again = estimate(mode="plain", group=None, period_s=0.01, arm="three-joint", periods=4)
    assert again["cached"] is True and again["joints"] == names


def test_preflight_encrypted_three_joints_builds_every_joint() -> None:
    m = measure_ms("encrypted", "safe-128", arm="three-joint", periods=2)
    assert m["joints"] == list(resolve_arm("three-joint").names)
    assert m["per_period_ms"] > 0.0


def test_preflight_unknown_arm_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="no-such-arm"):
        estimate(mode="plain", group=None, period_s=0.01, arm="no-such-arm")
