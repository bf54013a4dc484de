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
import operator
from collections.abc import Callable, Mapping, Sequence
from itertools import repeat
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from encbilat.control.interface import JointController, JointOutput, PeerMessage
from encbilat.control.observers import PseudoDerivative
from encbilat.errors import ConfigError
from encbilat.steprow import JOINTS, StepRow

__all__ = ["JOINTS", "Limited", "Side", "StepRow"]

_NAN = math.nan
_call = operator.call
_pd_step = PseudoDerivative.step
_flat = StepRow.flat


class Limited(NamedTuple):
    """What :meth:`Side.limit` made of the commanded currents (a tuple: made every
    period, cheaper than a frozen dataclass)."""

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
        n = self._n = len(self.joints)
        self.controllers: dict[str, JointController] = {}
        self._ctrl: list[JointController] = []
        self.set_controllers(controllers)
        self._f = [f_hat[j] for j in self.joints]
        self._pd = [PseudoDerivative(g_p[j], period_s) for j in self.joints]
        # Per-joint state as lists of Python floats: for a handful of joints a scalar loop
        # is several times faster than numpy calls on tiny arrays, and this runs every
        # period on both sides. Arrays are made only where a caller needs one.
        self._imax = [float(current_max[j]) for j in self.joints]
        self._amin = [-math.inf] * n if angle_min is None else \
            [float(angle_min[j]) for j in self.joints]
        self._amax = [math.inf] * n if angle_max is None else \
            [float(angle_max[j]) for j in self.joints]
        self._ranged = angle_min is not None or angle_max is not None
        self._no_sat = (0,) * n
        self._has_last = False
        self._th: list[float] = [0.0] * n  # θ_k
        self._w: list[float] = [0.0] * n  # ω_k
        self._fh: list[float] = [0.0] * n  # f̂(θ_k, ω_k)

    @property
    def theta(self) -> tuple[float, ...]:
        """θ_k per joint (rad), from the last :meth:`sense`."""
        return tuple(self._th)

    def angle(self, index: int) -> float:
        """θ_k of one joint, by its index in ``joints`` (no tuple of all of them)."""
        return self._th[index]

    @property
    def omega(self) -> tuple[float, ...]:
        """ω_k per joint (rad/s), from the last :meth:`sense`."""
        return tuple(self._w)

    @property
    def f_hat(self) -> tuple[float, ...]:
        """f̂(θ_k, ω_k) per joint (Nm), from the last :meth:`sense`."""
        return tuple(self._fh)

    def set_controllers(self, controllers: Mapping[str, JointController]) -> None:
        """Replace the joint controllers (a node rebuilds them after a resume; it starts
        with none until the handshake)."""
        missing = [j for j in self.joints if j not in controllers]
        if missing and controllers:
            raise ConfigError(f"{self.role}: no controller for joint(s) {missing}")
        self.controllers = dict(controllers)
        self._ctrl = [self.controllers[j] for j in self.joints if j in self.controllers]
        # bound methods, mapped over the joints each period (no per-call attribute look-up)
        self._out_fns = [c.outgoing for c in self._ctrl]
        self._in_fns = [c.incoming for c in self._ctrl]
        self._step_fns = [c.step for c in self._ctrl]

    # ---------------------------------------------------------------- sense
    def sense(self, gap_periods: int = 1) -> list[float]:
        """Read θ_k from the arm, compute ω_k and f̂_k(θ_k, ω_k); returns θ_k (a list the
        side keeps: do not modify it).

        ``gap_periods`` > 1 (periods were skipped on real hardware): ω is the mean speed
        over the real elapsed time and the derivative filters restart there, instead of
        seeing the whole gap as one step.
        """
        raw = self.arm.read_angles()
        th = raw.tolist() if type(raw) is np.ndarray else [float(a) for a in raw]
        if len(th) != self._n:
            raise ConfigError(f"{self.role}: the arm read {len(th)} angles for the joints "
                              f"{list(self.joints)}")  # fmt: skip
        if gap_periods > 1 and self._has_last:
            dt = gap_periods * self.T
            w = [(a - b) / dt for a, b in zip(th, self._th)]
            for pd, a, b in zip(self._pd, th, w):
                pd.reset(a, b)
        else:
            w = list(map(_pd_step, self._pd, th))
        self._has_last = True
        self._th, self._w = th, w
        self._fh = list(map(_call, self._f, th, w))
        return th

    # ---------------------------------------------------------------- link side
    def outgoing(self, step: int | None) -> dict[str, PeerMessage]:
        """θ_k and τ̂_e per joint for the peer (encrypted: under the peer's key)."""
        return dict(zip(self.joints, map(_call, self._out_fns, self._th, repeat(step))))

    def incoming(self, peer: Mapping[str, PeerMessage]) -> None:
        """Feed the peer's messages to the joint controllers (encrypted: decrypt them)."""
        for fn, j in zip(self._in_fns, self.joints):
            fn(peer[j])

    # ---------------------------------------------------------------- control
    def control(self) -> list[JointOutput]:
        """Step every joint's controller on (θ_k, ω_k, f̂_k); the outputs in joint order."""
        return list(map(_call, self._step_fns, self._th, self._w, self._fh))

    def limit(self, commanded: Sequence[float] | npt.NDArray[np.float64]) -> Limited:
        """The plant-side limits, the ONE place they are applied.

        A non-finite command becomes 0; the current is clipped at ±rated; at a joint
        range limit, current that pushes further out is refused (0).
        """
        ranged = self._ranged
        if not ranged and type(commanded) is list:
            # the lock-step path (floats from the controllers, no range guard): when every
            # command is a float within its rating (NaN is not) it is applied as it is
            for c, m in zip(commanded, self._imax):
                if type(c) is not float or not -m <= c <= m:
                    break
            else:
                return Limited(tuple(commanded), self._no_sat, False, False, False)
        applied: list[float] = []
        sat: list[int] = []
        saturated = joint_limit = nonfinite = False
        for c, m, th, lo, hi in zip(commanded, self._imax, self._th, self._amin, self._amax):
            a = c = float(c)
            if not -m <= a <= m:  # the common case skips the rest (NaN lands here too)
                if not math.isfinite(a):
                    a, nonfinite = 0.0, True
                elif a > m:
                    a, saturated = m, True
                else:
                    a, saturated = -m, True
            if ranged and ((th <= lo and a < 0.0) or (th >= hi and a > 0.0)):
                a, joint_limit = 0.0, True
            applied.append(a)
            sat.append(0 if a == c else 1)
        return Limited(tuple(applied), tuple(sat), saturated, joint_limit, nonfinite)

    def apply(self, currents: Sequence[float]) -> None:
        """Write the (limited) currents to the arm, one value per joint in joint order
        (the driver gets them as one sequence, as its protocol allows)."""
        self.arm.write_currents(currents)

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

    def row_values(
        self,
        step: int,
        commanded: Sequence[float],
        limited: Limited,
        outputs: Sequence[JointOutput] | None = None,
        compute_ms: float = _NAN,
        jitter_ms: float = _NAN,
        deadline_miss: int = 0,
        stale_input: int = 0,
        safety_state: int = 0,
        key_epoch: int = 0,
    ) -> tuple[Any, ...]:
        """``row(...).values()`` without building the :class:`StepRow`: the per-period
        path of both drivers (one tuple in :meth:`StepRow.columns` order)."""
        tau_e: Sequence[float]
        tau_d: Sequence[float]
        delta: Sequence[float]
        if outputs is None:
            tau_e = tau_d = delta = (_NAN,) * self._n
        else:
            tau_e = [o.tau_e for o in outputs]
            tau_d = [o.tau_d for o in outputs]
            delta = [o.delta for o in outputs]
        # positional: a keyword call costs more than the rest of this method
        return _flat(step, step * self.T, self._th, self._w, limited.applied, commanded,
                     tau_e, tau_d, delta, self._fh, compute_ms, limited.sat, jitter_ms,
                     deadline_miss, stale_input, safety_state, key_epoch)  # fmt: skip
