"""The one-period Side and StepRow: joint-generic, limits in one place, record format kept."""

from __future__ import annotations

import math

from encbilat.control.bilateral import controller_matrix
from encbilat.control.interface import PeerMessage
from encbilat.control.params import SEED_YAW
from encbilat.control.plain import PlainJointController
from encbilat.node.side import Side
from encbilat.plant.driver import current_vector
from encbilat.record import NODE_COLUMNS
from encbilat.steprow import StepRow

#: The record's columns as main wrote them literally before StepRow (format unchanged).
_SEED_COLUMNS = (
    "step", "t",
    "theta_yaw", "theta_pitch", "omega_yaw", "omega_pitch",
    "i_yaw", "i_pitch", "i_cmd_yaw", "i_cmd_pitch",
    "tau_e_yaw", "tau_e_pitch", "tau_d_yaw", "tau_d_pitch",
    "delta_yaw", "delta_pitch", "f_hat_yaw", "f_hat_pitch",
    "compute_ms", "sat_yaw", "sat_pitch",
    "jitter_ms", "deadline_miss", "stale_input", "safety_state", "key_epoch",
)  # fmt: skip

JOINTS3 = ("yaw", "shoulder", "elbow")


class _Arm:
    def __init__(self, angles: list[float]) -> None:
        self.angles = angles
        self.written: list[tuple[float, ...]] = []

    def read_angles(self) -> tuple[float, ...]:
        return tuple(self.angles)

    def write_currents(self, i: object, *more: float) -> None:
        # the driver protocol: one array over the joints (or one float per joint)
        self.written.append(tuple(current_vector(len(self.angles), i, more)))


def test_columns_are_the_seed_format() -> None:
    assert NODE_COLUMNS == _SEED_COLUMNS == StepRow.columns()


def test_columns_follow_the_joint_list() -> None:
    cols = StepRow.columns(JOINTS3)
    assert len(cols) == len(_SEED_COLUMNS) + 9  # nine per-joint fields, one more joint
    assert cols[2:5] == ("theta_yaw", "theta_shoulder", "theta_elbow")
    assert "sat_elbow" in cols and "f_hat_shoulder" in cols


def _side(arm: _Arm, T: float = 0.02) -> Side:
    phi = controller_matrix(SEED_YAW, T)
    ctrls = {j: PlainJointController(phi, "leader") for j in JOINTS3}
    return Side(
        "leader", arm, ctrls, {j: (lambda th, w: 0.0) for j in JOINTS3}, T,
        {j: SEED_YAW.g_p for j in JOINTS3},
        current_max={"yaw": 1.0, "shoulder": 2.0, "elbow": 0.5},
        angle_min={j: -1.0 for j in JOINTS3}, angle_max={j: 1.0 for j in JOINTS3},
        joints=JOINTS3,
    )  # fmt: skip


def test_three_joint_period() -> None:
    arm = _Arm([0.1, 0.2, 0.3])
    side = _side(arm)
    for k in range(3):
        side.sense()
        out = side.outgoing(k)
        assert set(out) == set(JOINTS3)
        side.incoming({j: PeerMessage(0.0, 0.0) for j in JOINTS3})
        outs = side.control()
        cmd = [o.current for o in outs]
        lim = side.limit(cmd)
        side.apply(lim.applied)
        row = side.row(k, cmd, lim, outs, compute_ms=0.1)
        assert len(row.values()) == len(StepRow.columns(JOINTS3))
        assert row.get("theta_elbow", JOINTS3) == 0.3
        assert row.get("i_cmd_shoulder", JOINTS3) == cmd[1]
    assert len(arm.written) == 3 and len(arm.written[0]) == 3


def test_limits_in_one_place() -> None:
    arm = _Arm([0.0, 1.5, -1.5])  # shoulder beyond its upper range, elbow beyond lower
    side = _side(arm)
    side.sense()
    lim = side.limit([5.0, 0.3, -0.2])
    assert lim.applied == (1.0, 0.0, 0.0)  # clipped; pushing further out refused
    assert lim.sat == (1, 1, 1) and lim.saturated and lim.joint_limit
    lim = side.limit([-0.5, -0.3, 0.2])  # back into the range: allowed
    assert lim.applied == (-0.5, -0.3, 0.2) and lim.sat == (0, 0, 0)
    lim = side.limit([math.nan, 0.0, 0.0])
    assert lim.nonfinite and lim.applied[0] == 0.0 and lim.sat[0] == 1


def test_gap_restarts_the_derivative() -> None:
    arm = _Arm([0.0, 0.0, 0.0])
    side = _side(arm, T=0.01)
    side.sense()
    arm.angles = [0.05, 0.0, -0.05]
    side.sense(gap_periods=5)  # five periods elapsed: mean speed over 50 ms
    assert all(abs(a - b) < 1e-12 for a, b in zip(side.omega, (1.0, 0.0, -1.0)))


def test_row_values_is_the_row_flattened() -> None:
    # The drivers record row_values() (no StepRow built per period): it must be the
    # same tuple as the StepRow's values, in the columns' order.
    arm = _Arm([0.1, -0.2, 0.3])
    side = _side(arm)
    side.sense()
    side.incoming({j: PeerMessage(0.05, 0.01) for j in JOINTS3})
    outs = side.control()
    cmd = [o.current for o in outs]
    lim = side.limit(cmd)
    kw = dict(compute_ms=0.2, jitter_ms=0.1, deadline_miss=1, stale_input=1,
              safety_state=2, key_epoch=3)
    assert side.row_values(4, cmd, lim, outs, **kw) == side.row(4, cmd, lim, outs, **kw).values()
    none = side.row_values(4, cmd, lim, None)
    assert none == side.row(4, cmd, lim, None).values()
    assert math.isnan(none[StepRow.columns(JOINTS3).index("tau_e_elbow")])
    assert side.theta == (0.1, -0.2, 0.3)  # the side's state, read-only copies


def _unranged_side(arm: _Arm, current_max: dict[str, float]) -> Side:
    """A Side with rated currents but no angle limits (the lock-step runner's)."""
    phi = controller_matrix(SEED_YAW, 0.02)
    return Side("leader", arm, {j: PlainJointController(phi, "leader") for j in JOINTS3},
                {j: (lambda th, w: 0.0) for j in JOINTS3}, 0.02,
                {j: SEED_YAW.g_p for j in JOINTS3}, current_max=current_max,
                joints=JOINTS3)  # fmt: skip


def test_limits_nonfinite_and_unranged() -> None:
    side = _unranged_side(_Arm([5.0, 0.0, 0.0]), {j: 1.0 for j in JOINTS3})
    side.sense()
    lim = side.limit([math.inf, -math.inf, 0.5])
    assert lim.applied == (0.0, 0.0, 0.5) and lim.nonfinite and not lim.saturated
    lim = side.limit([0.3, -3.0, 1.0])  # far outside any range: no range guard here
    assert lim.applied == (0.3, -1.0, 1.0) and lim.sat == (0, 1, 0)
    assert lim.saturated and not lim.joint_limit


def test_limit_fast_path_matches_the_general_one() -> None:
    # Without a range guard, a list of in-rating floats is applied as it is (the lock-step
    # path); anything else takes the general path. Both must give the same Limited.
    side = _unranged_side(_Arm([0.0, 0.0, 0.0]), {"yaw": 1.0, "shoulder": 2.0, "elbow": 0.5})
    side.sense()
    for cmd in ([0.3, -1.9, 0.5], [1.0, 2.0, -0.5], [0.3, 2.5, 0.0], [0.1, math.nan, 0.0],
                [1, 0, 0], [0.0, -0.0, 0.25]):
        fast = side.limit(cmd)
        general = side.limit(tuple(cmd))  # a tuple is never taken on the fast path
        assert fast == general, cmd
        assert all(type(a) is float for a in fast.applied)
    lim = side.limit([0.3, 2.5, 0.0])
    assert lim.applied == (0.3, 2.0, 0.0) and lim.sat == (0, 1, 0) and lim.saturated
