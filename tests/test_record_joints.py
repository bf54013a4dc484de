"""How a node or trial record finds its joints: given, meta, the columns, the seed's."""

from __future__ import annotations

import pytest

from encbilat.errors import ConfigError
from encbilat.record import JOINTS, NodeRecord, TrialRecord, trial_columns


def test_node_record_joints_from_argument_meta_columns_or_seed() -> None:
    data = {"step": [0, 1], "t": [0.0, 0.01], "theta_elbow": [0.1, 0.2], "theta_yaw": [0.0, 0.0]}
    assert NodeRecord("leader", data, joints=("a", "b")).joints == ("a", "b")
    assert NodeRecord("leader", data, {"joints": ["yaw", "pitch", "elbow"]}).joints == \
        ("yaw", "pitch", "elbow")
    assert NodeRecord("leader", data).joints == ("elbow", "yaw")  # the columns' order
    assert NodeRecord("leader", {"step": [0], "t": [0.0]}).joints == JOINTS


def test_trial_record_joints_from_its_theta_l_columns() -> None:
    joints = ("yaw", "shoulder", "elbow")
    data = {c: [0.0, 0.01] for c in trial_columns(joints)}
    rec = TrialRecord(data)
    assert rec.joints == joints
    assert TrialRecord(data, {"joints": list(joints)}).joints == joints


@pytest.mark.parametrize("bad", ["yaw", [1, 2], ["yaw", ""]])
def test_bad_joint_lists_are_refused(bad: object) -> None:
    with pytest.raises(ConfigError, match="joint names"):
        NodeRecord("leader", {"step": [0], "t": [0.0]}, {"joints": bad})
    with pytest.raises(ConfigError, match="joint names"):
        NodeRecord("leader", {"step": [0], "t": [0.0]}, joints=bad)  # type: ignore[arg-type]
