"""One control step of one side as a record row: the record's columns, defined once.

:class:`StepRow` holds one period's values; :meth:`StepRow.columns` derives the column
names from its fields × the arm's joints (per-joint fields become ``<field>_<joint>``):
that is :data:`encbilat.record.NODE_COLUMNS`. It sits at the bottom layer (next
to :mod:`encbilat.errors`) so that the node, which writes rows, and the trial record,
which stores them, both point down to it.

Example:
    >>> StepRow.columns(("yaw", "pitch"))[:6]
    ('step', 't', 'theta_yaw', 'theta_pitch', 'omega_yaw', 'omega_pitch')
    >>> r = StepRow(step=3, t=0.06, theta=(0.1, 0.2), sat=(1, 0))
    >>> r.values()[:4], r.get("sat_yaw")
    ((3, 0.06, 0.1, 0.2), 1)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

__all__ = ["JOINTS", "StepRow"]

#: The seed arm's joints, in record order.
JOINTS: tuple[str, ...] = ("yaw", "pitch")

_NAN = math.nan


def _per_joint() -> Any:
    return field(default=(), metadata={"per_joint": True})


@dataclass(frozen=True, slots=True)
class StepRow:
    """One control step of one side: the record's columns, defined once.

    Per-joint fields are tuples in the side's joint order; :meth:`columns` names them
    ``<field>_<joint>``. Units: angles rad, speeds rad/s, currents A, torques Nm, times
    ms. ``safety_state`` is :attr:`encbilat.node.safety.SafetyState.code`.
    """

    step: int
    t: float
    theta: tuple[float, ...] = _per_joint()
    omega: tuple[float, ...] = _per_joint()
    i: tuple[float, ...] = _per_joint()  # applied (after the limits)
    i_cmd: tuple[float, ...] = _per_joint()  # what the controller asked for
    tau_e: tuple[float, ...] = _per_joint()
    tau_d: tuple[float, ...] = _per_joint()
    delta: tuple[float, ...] = _per_joint()
    f_hat: tuple[float, ...] = _per_joint()
    compute_ms: float = _NAN
    sat: tuple[int, ...] = _per_joint()
    jitter_ms: float = _NAN
    deadline_miss: int = 0
    stale_input: int = 0
    safety_state: int = 0
    key_epoch: int = 0

    @staticmethod
    def columns(joints: Sequence[str] = JOINTS) -> tuple[str, ...]:
        """The record's column names for these joints, in row order."""
        out: list[str] = []
        for f in fields(StepRow):
            if f.metadata.get("per_joint"):
                out += [f"{f.name}_{j}" for j in joints]
            else:
                out.append(f.name)
        return tuple(out)

    def values(self) -> tuple[Any, ...]:
        """The row's values in :meth:`columns` order (per-joint fields flattened)."""
        return (self.step, self.t, *self.theta, *self.omega, *self.i, *self.i_cmd,
                *self.tau_e, *self.tau_d, *self.delta, *self.f_hat, self.compute_ms,
                *self.sat, self.jitter_ms, self.deadline_miss, self.stale_input,
                self.safety_state, self.key_epoch)  # fmt: skip

    @staticmethod
    def flat(
        step: int,
        t: float,
        theta: Sequence[float] = (),
        omega: Sequence[float] = (),
        i: Sequence[float] = (),
        i_cmd: Sequence[float] = (),
        tau_e: Sequence[float] = (),
        tau_d: Sequence[float] = (),
        delta: Sequence[float] = (),
        f_hat: Sequence[float] = (),
        compute_ms: float = _NAN,
        sat: Sequence[int] = (),
        jitter_ms: float = _NAN,
        deadline_miss: int = 0,
        stale_input: int = 0,
        safety_state: int = 0,
        key_epoch: int = 0,
    ) -> tuple[Any, ...]:
        """``StepRow(...).values()`` without building the row (the same arguments, any
        sequences per joint): the drivers' per-period path, where a row object costs
        more than the rest of a plaintext period's bookkeeping."""
        return (step, t, *theta, *omega, *i, *i_cmd, *tau_e, *tau_d, *delta, *f_hat,
                compute_ms, *sat, jitter_ms, deadline_miss, stale_input, safety_state,
                key_epoch)  # fmt: skip

    def get(self, column: str, joints: Sequence[str] = JOINTS) -> Any:
        """One value by its column name (``row.get("theta_pitch")``); KeyError if none."""
        if column in _FIELD_NAMES and column not in _PER_JOINT:
            return getattr(self, column)
        for name in _PER_JOINT:
            prefix = name + "_"
            if column.startswith(prefix) and column[len(prefix):] in joints:
                return getattr(self, name)[list(joints).index(column[len(prefix):])]
        raise KeyError(f"no column {column!r} in a step row; columns are "
                       f"{list(StepRow.columns(joints))}")


_FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in fields(StepRow))
_PER_JOINT: frozenset[str] = frozenset(
    f.name for f in fields(StepRow) if f.metadata.get("per_joint")
)
# values() and flat() spell the field order out for speed; it must be the dataclass's order
assert _FIELD_NAMES == ("step", "t", "theta", "omega", "i", "i_cmd", "tau_e", "tau_d",
                        "delta", "f_hat", "compute_ms", "sat", "jitter_ms", "deadline_miss",
                        "stale_input", "safety_state", "key_epoch"), _FIELD_NAMES


