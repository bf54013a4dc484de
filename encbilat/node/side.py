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

from encbilat.control.interface import JointController, JointOutput, PeerMessage
from encbilat.control.observers import PseudoDerivative
from encbilat.steprow import JOINTS, StepRow

__all__ = ["JOINTS", "Limited", "Side", "StepRow"]

_NAN = math.nan


@dataclass(frozen=True, slots=True)
class Limited:
    """What :meth:`Side.limit` made of the commanded currents."""

    applied: tuple[float, ...]
    sat: tuple[int, ...]  # per joint: 1 if the applied current differs from the command
    saturated: bool  # some joint clipped at its rated current
    joint_limit: bool  # some joint refused current that pushes beyond its range
    nonfinite: bool  # some command was NaN/inf (applied as 0)


class Side:
    """One side (leader or follower) of the bilateral loop: one period's phases.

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
        self.controllers: dict[str, JointController] = dict(controllers)
        self._f = [f_hat[j] for j in self.joints]
        self._pd = [PseudoDerivative(g_p[j], period_s) for j in self.joints]
        self._imax = [float(current_max[j]) for j in self.joints]
        n = len(self.joints)
        self._amin = [-math.inf] * n if angle_min is None else [angle_min[j] for j in self.joints]
        self._amax = [math.inf] * n if angle_max is None else [angle_max[j] for j in self.joints]
        self.theta: tuple[float, ...] = (0.0,) * n
        self.omega: tuple[float, ...] = (0.0,) * n
        self.f_hat: tuple[float, ...] = (0.0,) * n
        self._last_theta: tuple[float, ...] | None = None

    def set_controllers(self, controllers: Mapping[str, JointController]) -> None:
        """Replace the joint controllers (a node rebuilds them after a resume)."""
        self.controllers = dict(controllers)

    # ---------------------------------------------------------------- sense
    def sense(self, gap_periods: int = 1) -> tuple[float, ...]:
        """Read θ_k from the arm, compute ω_k and f̂_k(θ_k, ω_k); returns θ_k.

        ``gap_periods`` > 1 (periods were skipped on real hardware): ω is the mean speed
        over the real elapsed time and the derivative filters restart there, instead of
        seeing the whole gap as one step.
        """
        theta = tuple([float(v) for v in self.arm.read_angles()])
        last = self._last_theta
        if gap_periods > 1 and last is not None:
            omega = tuple([(th - th0) / (gap_periods * self.T) for th, th0 in zip(theta, last)])
            for pd, th, w in zip(self._pd, theta, omega):
                pd.reset(th, w)
        else:
            omega = tuple([pd.step(th) for pd, th in zip(self._pd, theta)])
        self._last_theta = theta
        self.theta, self.omega = theta, omega
        self.f_hat = tuple([f(th, w) for f, th, w in zip(self._f, theta, omega)])
        return theta

    # ---------------------------------------------------------------- link side
    def outgoing(self, step: int | None) -> dict[str, PeerMessage]:
        """θ_k and τ̂_e per joint for the peer (encrypted: under the peer's key)."""
        th = self.theta
        return {j: self.controllers[j].outgoing(th[n], step) for n, j in enumerate(self.joints)}

    def incoming(self, peer: Mapping[str, PeerMessage]) -> None:
        """Feed the peer's messages to the joint controllers (encrypted: decrypt them)."""
        for j in self.joints:
            self.controllers[j].incoming(peer[j])

    # ---------------------------------------------------------------- control
    def control(self) -> list[JointOutput]:
        """Step every joint's controller on (θ_k, ω_k, f̂_k); the outputs in joint order."""
        th, w, f = self.theta, self.omega, self.f_hat
        return [self.controllers[j].step(th[n], w[n], f[n]) for n, j in enumerate(self.joints)]

    def limit(self, commanded: Sequence[float]) -> Limited:
        """The plant-side limits, the ONE place they are applied.

        A non-finite command becomes 0; the current is clipped at ±rated; at a joint
        range limit, current that pushes further out is refused (0).
        """
        applied: list[float] = []
        sat: list[int] = []
        saturated = joint_limit = nonfinite = False
        for n, c in enumerate(commanded):
            c = float(c)
            a = c
            if not math.isfinite(a):
                a, nonfinite = 0.0, True
            m = self._imax[n]
            if a > m:
                a, saturated = m, True
            elif a < -m:
                a, saturated = -m, True
            th = self.theta[n]
            if (th <= self._amin[n] and a < 0.0) or (th >= self._amax[n] and a > 0.0):
                a, joint_limit = 0.0, True
            applied.append(a)
            sat.append(int(a != c))
        return Limited(tuple(applied), tuple(sat), saturated, joint_limit, nonfinite)

    def apply(self, currents: Sequence[float]) -> None:
        """Write the (limited) currents to the arm."""
        self.arm.write_currents(*currents)

    def row(
        self,
        step: int,
        commanded: Sequence[float],
        limited: Limited,
        outputs: Sequence[JointOutput] | None = None,
        **fields_: Any,
    ) -> StepRow:
        """The record row of this period (``outputs`` None: no controller ran → NaN)."""
        n = len(self.joints)
        if outputs is None:
            nan = (_NAN,) * n
            tau_e = tau_d = delta = nan
        else:
            tau_e = tuple(o.tau_e for o in outputs)
            tau_d = tuple(o.tau_d for o in outputs)
            delta = tuple(o.delta for o in outputs)
        return StepRow(
            step=step, t=step * self.T, theta=self.theta, omega=self.omega,
            i=limited.applied, i_cmd=tuple(float(c) for c in commanded), tau_e=tau_e,
            tau_d=tau_d, delta=delta, f_hat=self.f_hat, sat=limited.sat, **fields_,
        )  # fmt: skip
