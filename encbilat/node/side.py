"""One side's control period, written once: sense → encrypt → controller → decrypt →
limits → actuate → outgoing, and the record row it produces.

:class:`Side` holds one side's arm, its joint controllers, f̂ and the pseudo-derivative
per joint, and offers the period's phases as methods. Both drivers of a period use it:

- the lock-step runner (:mod:`encbilat.trial.runner`):
  ``sense`` → ``outgoing`` → (exchange) → ``incoming`` → ``control`` → ``apply``;
- the real-time node (:mod:`encbilat.node.loop`): ``sense`` → ``control`` →
  ``apply`` → ``outgoing``, with ``incoming`` run when a packet arrives (the peer's
  ciphertexts are decrypted before the period needs them).

Saturation and the joint-range guard are applied only in :meth:`Side.limit`.
Everything is iterated over the side's joint names (``joints``), so an arm with more
joints only changes the joint list.

Each period yields one :class:`~encbilat.steprow.StepRow` (:meth:`Side.row`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from encbilat.control.interface import JointController, JointOutput, PeerMessage
from encbilat.control.observers import PseudoDerivative
from encbilat.errors import ConfigError
from encbilat.steprow import JOINTS, StepRow

__all__ = ["JOINTS", "Limited", "Side", "StepRow"]

_NAN = math.nan


@dataclass(frozen=True, slots=True)
class Limited:
    """What :meth:`Side.limit` made of the commanded currents."""

    applied: tuple[float, ...]  # per joint, after the limits
    sat: tuple[int, ...]  # per joint: 1 if the applied current differs from the command
    saturated: bool  # some joint clipped at its rated current
    joint_limit: bool  # some joint refused current that pushes beyond its range
    nonfinite: bool  # some command was NaN/inf (applied as 0)


class Side:
    """One side (leader or follower) of the bilateral loop: one period's phases.

    The per-joint state (θ, ω, f̂, limits) lives in numpy arrays allocated once, in the
    order of ``joints``; a period only writes into them.

    Args:
        role: "leader" or "follower".
        arm: the arm driver (``read_angles``, ``write_currents``).
        controllers: joint name → :class:`~encbilat.control.interface.JointController`.
        f_hat: joint name → f̂(θ, ω) (Nm).
        period_s: T.
        g_p: joint name → pseudo-derivative cut-off (rad/s).
        current_max, angle_min, angle_max: joint name → plant-side limits (A, rad).
        joints: the joint names, in the driver's and the record's order.
    """

    def __init__(
        self,
        role: str,
        arm: Any,
        controllers: Mapping[str, JointController],
        f_hat: Mapping[str, Callable[[float, float], float]],
        period_s: float,
        g_p: Mapping[str, float],
        *,
        current_max: Mapping[str, float],
        angle_min: Mapping[str, float] | None = None,
        angle_max: Mapping[str, float] | None = None,
        joints: Sequence[str] = JOINTS,
    ) -> None:
        self.role = role
        self.arm = arm
        self.joints = tuple(joints)
        self.T = period_s
        n = len(self.joints)
        self.controllers: dict[str, JointController] = {}
        self._ctrl: list[JointController] = []
        self.set_controllers(controllers)
        self._f = [f_hat[j] for j in self.joints]
        self._pd = [PseudoDerivative(g_p[j], period_s) for j in self.joints]
        self._imax = np.array([float(current_max[j]) for j in self.joints])
        self._amin = np.full(n, -np.inf) if angle_min is None else \
            np.array([float(angle_min[j]) for j in self.joints])
        self._amax = np.full(n, np.inf) if angle_max is None else \
            np.array([float(angle_max[j]) for j in self.joints])
        self._imax_l = self._imax.tolist()
        self._amin_l = self._amin.tolist()
        self._amax_l = self._amax.tolist()
        self._out = np.zeros(n)  # the currents written to the arm
        self.theta = np.zeros(n)
        self.omega = np.zeros(n)
        self.f_hat = np.zeros(n)
        self._has_last = False
        # the same values as Python floats, for the scalar controllers and the row
        self._th: list[float] = [0.0] * n
        self._w: list[float] = [0.0] * n
        self._fh: list[float] = [0.0] * n

    def set_controllers(self, controllers: Mapping[str, JointController]) -> None:
        """Replace the joint controllers (a node rebuilds them after a resume; it starts
        with none until the handshake)."""
        missing = [j for j in self.joints if j not in controllers]
        if missing and controllers:
            raise ConfigError(f"{self.role}: no controller for joint(s) {missing}")
        self.controllers = dict(controllers)
        self._ctrl = [self.controllers[j] for j in self.joints if j in self.controllers]

    # ---------------------------------------------------------------- sense
    def sense(self, gap_periods: int = 1) -> npt.NDArray[np.float64]:
        """Read θ_k from the arm, compute ω_k and f̂_k(θ_k, ω_k); returns θ_k.

        ``gap_periods`` > 1 (periods were skipped on real hardware): ω is the mean speed
        over the real elapsed time and the derivative filters restart there, instead of
        seeing the whole gap as one step.
        """
        theta = self.theta
        theta[:] = self.arm.read_angles()
        th = theta.tolist()
        if gap_periods > 1 and self._has_last:
            dt = gap_periods * self.T
            w = [(a - b) / dt for a, b in zip(th, self._th)]
            for pd, a, b in zip(self._pd, th, w):
                pd.reset(a, b)
        else:
            w = [pd.step(a) for pd, a in zip(self._pd, th)]
        self._has_last = True
        fh = [f(a, b) for f, a, b in zip(self._f, th, w)]
        self.omega[:] = w
        self.f_hat[:] = fh
        self._th, self._w, self._fh = th, w, fh
        return theta

    # ---------------------------------------------------------------- link side
    def outgoing(self, step: int | None) -> dict[str, PeerMessage]:
        """θ_k and τ̂_e per joint for the peer (encrypted: under the peer's key)."""
        return {j: c.outgoing(a, step) for j, c, a in zip(self.joints, self._ctrl, self._th)}

    def incoming(self, peer: Mapping[str, PeerMessage]) -> None:
        """Feed the peer's messages to the joint controllers (encrypted: decrypt them)."""
        for j, c in zip(self.joints, self._ctrl):
            c.incoming(peer[j])

    # ---------------------------------------------------------------- control
    def control(self) -> list[JointOutput]:
        """Step every joint's controller on (θ_k, ω_k, f̂_k); the outputs in joint order."""
        return [c.step(a, b, f) for c, a, b, f in zip(self._ctrl, self._th, self._w, self._fh)]

    def limit(self, commanded: Sequence[float] | npt.NDArray[np.float64]) -> Limited:
        """The plant-side limits, the ONE place they are applied.

        A non-finite command becomes 0; the current is clipped at ±rated; at a joint
        range limit, current that pushes further out is refused (0).
        """
        # A scalar loop: for a handful of joints it is several times faster than numpy
        # calls on tiny arrays, and this runs every period on both sides.
        applied: list[float] = []
        sat: list[int] = []
        saturated = joint_limit = nonfinite = False
        for c, m, th, lo, hi in zip(commanded, self._imax_l, self._th, self._amin_l,
                                    self._amax_l):  # fmt: skip
            c = float(c)
            a = c
            if not math.isfinite(a):
                a, nonfinite = 0.0, True
            if a > m:
                a, saturated = m, True
            elif a < -m:
                a, saturated = -m, True
            if (th <= lo and a < 0.0) or (th >= hi and a > 0.0):
                a, joint_limit = 0.0, True
            applied.append(a)
            sat.append(int(a != c))
        return Limited(tuple(applied), tuple(sat), saturated, joint_limit, nonfinite)

    def apply(self, currents: Sequence[float] | npt.NDArray[np.float64]) -> None:
        """Write the (limited) currents to the arm (one array over the joints)."""
        out = self._out
        out[:] = currents
        self.arm.write_currents(out)

    def row(
        self,
        step: int,
        commanded: Sequence[float],
        limited: Limited,
        outputs: Sequence[JointOutput] | None = None,
        **fields_: Any,
    ) -> StepRow:
        """The record row of this period (``outputs`` None: no controller ran → NaN)."""
        if outputs is None:
            nan = (_NAN,) * len(self.joints)
            tau_e = tau_d = delta = nan
        else:
            tau_e = tuple([o.tau_e for o in outputs])
            tau_d = tuple([o.tau_d for o in outputs])
            delta = tuple([o.delta for o in outputs])
        return StepRow(
            step, step * self.T, tuple(self._th), tuple(self._w),
            limited.applied, tuple([float(c) for c in commanded]), tau_e,
            tau_d, delta, tuple(self._fh), sat=limited.sat, **fields_,
        )  # fmt: skip
