"""Operators on the leader: a hand (spring-damper) pulling the leader toward a target.

A :class:`Hand` applies ``k (θ_t − θ) + c (ω_t − ω) + τ_push`` to its joint, where the
target (θ_t, ω_t, τ_push) comes from a :class:`Trajectory`:

- :class:`Sine` — ``center + amplitude·sin(2π f t + phase)``;
- :class:`Chirp` — a linear-frequency sweep f0 → f1 over a duration;
- :class:`HoldAndPush` — move to a hold angle, then push with a ramped torque, release;
- :class:`CsvTrajectory` — interpolated (t, θ[, τ_push]) samples, e.g. from a file;
- :class:`InteractiveTarget` — a target set from outside (thread-safe ``set``), used by
  the console.

Example:
    >>> from encbilat.plant.operator import Hand, Sine
    >>> hand = Hand(Sine(center=0.0, amplitude=0.5, freq_hz=0.25), stiffness=0.1, damping=0.01)
    >>> term = hand.terms(0.0)
    >>> term.theta_target, round(term.omega_target, 4)
    (0.0, 0.7854)
"""

from __future__ import annotations

import csv
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from encbilat.errors import ConfigError
from encbilat.plant.terms import SpringTerm

__all__ = [
    "Chirp",
    "Constant",
    "CsvTrajectory",
    "Hand",
    "HoldAndPush",
    "InteractiveTarget",
    "Sine",
    "Trajectory",
]


def _finite(owner: str, name: str, v: float) -> float:
    try:
        fv = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{owner}.{name}: expected a finite number, got {v!r}") from None
    if not math.isfinite(fv):
        raise ConfigError(f"{owner}.{name}: expected a finite number, got {v!r}")
    return fv


def _nonneg(owner: str, name: str, v: float) -> float:
    fv = _finite(owner, name, v)
    if fv < 0:
        raise ConfigError(f"{owner}.{name}: expected >= 0, got {fv!r}; fix: use a value >= 0")
    return fv


@runtime_checkable
class Trajectory(Protocol):
    """A hand target: ``sample(t) -> (θ_t [rad], ω_t [rad/s], τ_push [Nm])``."""

    def sample(self, t: float) -> tuple[float, float, float]:
        """Target angle θ_t (rad), its speed ω_t (rad/s) and a push (Nm) at time t."""
        ...


@dataclass(frozen=True, slots=True)
class Constant:
    """Hold one angle (optionally pushing with a constant torque)."""

    theta: float
    push: float = 0.0

    def sample(self, t: float) -> tuple[float, float, float]:
        """The constant target (θ, 0, push)."""
        return self.theta, 0.0, self.push


@dataclass(frozen=True, slots=True)
class Sine:
    """``center + amplitude·sin(2π·freq_hz·t + phase)`` (rad)."""

    center: float
    amplitude: float
    freq_hz: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        for n in ("center", "amplitude", "phase"):
            _finite("Sine", n, getattr(self, n))
        _nonneg("Sine", "freq_hz", self.freq_hz)

    def sample(self, t: float) -> tuple[float, float, float]:
        """Target (θ, ω, push) of the sine at time t."""
        w = 2.0 * math.pi * self.freq_hz
        arg = w * t + self.phase
        return self.center + self.amplitude * math.sin(arg), self.amplitude * w * math.cos(arg), 0.0


@dataclass(frozen=True, slots=True)
class Chirp:
    """Linear chirp: frequency f0 → f1 (Hz) over ``duration`` s, then held at f1."""

    center: float
    amplitude: float
    f0_hz: float
    f1_hz: float
    duration: float

    def __post_init__(self) -> None:
        _nonneg("Chirp", "f0_hz", self.f0_hz)
        _nonneg("Chirp", "f1_hz", self.f1_hz)
        if not self.duration > 0:
            raise ConfigError(f"Chirp.duration: expected > 0 s, got {self.duration!r}")

    def sample(self, t: float) -> tuple[float, float, float]:
        """Target (θ, ω, push) at time t of the frequency sweep."""
        k = (self.f1_hz - self.f0_hz) / self.duration
        if t <= self.duration:
            phase = 2.0 * math.pi * (self.f0_hz * t + 0.5 * k * t * t)
            freq = self.f0_hz + k * t
        else:
            phase = 2.0 * math.pi * (
                self.f0_hz * self.duration + 0.5 * k * self.duration**2
                + self.f1_hz * (t - self.duration)
            )  # fmt: skip
            freq = self.f1_hz
        w = 2.0 * math.pi * freq
        return (
            self.center + self.amplitude * math.sin(phase),
            self.amplitude * w * math.cos(phase),
            0.0,
        )


def _smooth(u: float) -> tuple[float, float]:
    """Cosine blend 0→1 on u ∈ [0, 1] and its derivative."""
    if u <= 0.0:
        return 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0
    return 0.5 - 0.5 * math.cos(math.pi * u), 0.5 * math.pi * math.sin(math.pi * u)


@dataclass(frozen=True, slots=True)
class HoldAndPush:
    """Move start → hold (cosine profile), push with a ramped torque, release, return.

    Timeline (s): ``[0, t_start)`` hold at ``start``; move over ``t_move``; settle until
    ``t_push``; push torque ramps 0 → ``push`` over ``t_ramp``, stays ``t_hold``, ramps back
    down over ``t_ramp``; then (if ``t_return`` > 0) moves back to ``start``.
    ``push`` > 0 pushes toward +θ.
    """

    start: float
    hold: float
    push: float
    t_start: float = 0.5
    t_move: float = 1.5
    t_push: float = 3.0
    t_ramp: float = 1.0
    t_hold: float = 2.0
    t_return: float = 1.5

    def __post_init__(self) -> None:
        for n in ("start", "hold", "push"):
            _finite("HoldAndPush", n, getattr(self, n))
        for n in ("t_start", "t_push", "t_hold", "t_return"):
            _nonneg("HoldAndPush", n, getattr(self, n))
        for n in ("t_move", "t_ramp"):
            if not _finite("HoldAndPush", n, getattr(self, n)) > 0:
                raise ConfigError(f"HoldAndPush.{n}: expected > 0 s, got {getattr(self, n)!r}")
        if self.t_push < self.t_start + self.t_move:
            raise ConfigError(
                f"HoldAndPush.t_push ({self.t_push}) must be >= t_start + t_move "
                f"({self.t_start + self.t_move}); fix: push after the move ends"
            )

    @property
    def t_release_end(self) -> float:
        """When the push is fully released."""
        return self.t_push + 2.0 * self.t_ramp + self.t_hold

    def push_at(self, t: float) -> float:
        """The push torque at t (Nm)."""
        up, _ = _smooth((t - self.t_push) / self.t_ramp)
        down, _ = _smooth((t - self.t_push - self.t_ramp - self.t_hold) / self.t_ramp)
        return self.push * (up - down)

    def sample(self, t: float) -> tuple[float, float, float]:
        """Target (θ, ω, push) at time t: move to the block, hold, push, release."""
        d = self.hold - self.start
        s, ds = _smooth((t - self.t_start) / self.t_move)
        theta, omega = self.start + d * s, d * ds / self.t_move
        if self.t_return > 0 and t > self.t_release_end:
            r, dr = _smooth((t - self.t_release_end) / self.t_return)
            theta, omega = self.hold - d * r, -d * dr / self.t_return
        return theta, omega, self.push_at(t)


class CsvTrajectory:
    """Piecewise-linear target from samples ``(t, θ[, τ_push])``; held after the end.

    Args:
        t: sample times in s (strictly increasing).
        theta: target angles in rad.
        push: optional push torques in Nm.
    """

    def __init__(
        self, t: npt.ArrayLike, theta: npt.ArrayLike, push: npt.ArrayLike | None = None
    ) -> None:
        self.t = np.asarray(t, dtype=float)
        self.theta = np.asarray(theta, dtype=float)
        self.push = np.zeros_like(self.t) if push is None else np.asarray(push, dtype=float)
        if self.t.ndim != 1 or self.t.size < 2:
            raise ConfigError("CsvTrajectory: expected at least 2 samples of t")
        if self.theta.shape != self.t.shape or self.push.shape != self.t.shape:
            raise ConfigError(
                f"CsvTrajectory: t, theta, push must have equal lengths, got "
                f"{self.t.size}, {self.theta.size}, {self.push.size}"
            )
        if not np.all(np.isfinite(self.t)) or not np.all(np.isfinite(self.theta)):
            raise ConfigError("CsvTrajectory: samples must be finite")
        if np.any(np.diff(self.t) <= 0):
            raise ConfigError("CsvTrajectory: t must be strictly increasing")
        self._slope = np.diff(self.theta) / np.diff(self.t)

    @classmethod
    def from_csv(cls, path: str | Path, *, degrees: bool = False) -> CsvTrajectory:
        """Read a CSV with header ``t,theta[,push]`` (θ in rad unless ``degrees``)."""
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows or "t" not in rows[0] or "theta" not in rows[0]:
            raise ConfigError(f"{path}: expected a CSV header with columns t,theta[,push]")
        t = [float(r["t"]) for r in rows]
        th = [float(r["theta"]) for r in rows]
        if degrees:
            th = [math.radians(v) for v in th]
        push = [float(r.get("push") or 0.0) for r in rows]
        return cls(t, th, push)

    def sample(self, t: float) -> tuple[float, float, float]:
        """Target (θ, ω, push) at time t, linearly interpolated from the file."""
        ts = self.t
        if t <= ts[0]:
            return float(self.theta[0]), 0.0, float(self.push[0])
        if t >= ts[-1]:
            return float(self.theta[-1]), 0.0, float(self.push[-1])
        i = int(np.searchsorted(ts, t, side="right")) - 1
        u = (t - ts[i]) / (ts[i + 1] - ts[i])
        theta = self.theta[i] + u * (self.theta[i + 1] - self.theta[i])
        push = self.push[i] + u * (self.push[i + 1] - self.push[i])
        return float(theta), float(self._slope[i]), float(push)


class InteractiveTarget:
    """A target set live from outside (e.g. the console); thread-safe.

    The target moves toward the last set value at most ``max_speed`` rad/s (so a jump in
    the console does not yank the arm).

    Example:
        >>> tgt = InteractiveTarget(0.0, max_speed=1.0)
        >>> tgt.set(0.5)
        >>> tgt.sample(0.0)[0]
        0.0
        >>> round(tgt.sample(0.1)[0], 3)   # 0.1 s later it moved 0.1 rad
        0.1
    """

    def __init__(self, theta: float = 0.0, *, max_speed: float = 2.0) -> None:
        self._lock = threading.Lock()
        self._goal = _finite("InteractiveTarget", "theta", theta)
        self._push = 0.0
        self._theta = self._goal
        self._t_last: float | None = None
        if not max_speed > 0:
            raise ConfigError(f"InteractiveTarget.max_speed: expected > 0, got {max_speed!r}")
        self.max_speed = float(max_speed)

    def set(self, theta: float, push: float = 0.0) -> None:
        """Set the goal angle (rad) and push torque (Nm); callable from any thread."""
        th = _finite("InteractiveTarget", "theta", theta)
        pu = _finite("InteractiveTarget", "push", push)
        with self._lock:
            self._goal, self._push = th, pu

    def get(self) -> tuple[float, float]:
        """The goal (θ, push) last set."""
        with self._lock:
            return self._goal, self._push

    def sample(self, t: float) -> tuple[float, float, float]:
        """Target (θ, ω, push) at t, moving toward the last set goal at max_speed."""
        with self._lock:
            goal, push = self._goal, self._push
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        step = self.max_speed * dt
        diff = goal - self._theta
        if abs(diff) <= step:
            self._theta = goal
            omega = 0.0
        else:
            self._theta += math.copysign(step, diff)
            omega = math.copysign(self.max_speed, diff)
        return self._theta, omega, push


class Hand:
    """An operator's hand: a spring-damper pulling the joint toward a trajectory.

    Args:
        trajectory: the target.
        stiffness: k in Nm/rad (≥ 0).
        damping: c in Nm s/rad (≥ 0).
    """

    def __init__(self, trajectory: Trajectory, stiffness: float, damping: float) -> None:
        if not isinstance(trajectory, Trajectory):
            raise ConfigError(
                f"Hand.trajectory: expected an object with sample(t), got {type(trajectory)!r}"
            )
        self.trajectory = trajectory
        self.stiffness = _nonneg("Hand", "stiffness", stiffness)
        self.damping = _nonneg("Hand", "damping", damping)
        self._last = (math.nan, math.nan, 0.0)

    @property
    def last_target(self) -> tuple[float, float, float]:
        """The target (θ_t, ω_t, τ_push) used by the last :meth:`terms` call."""
        return self._last

    def terms(self, t: float) -> SpringTerm:
        """The hand's spring-damper term toward the trajectory's target at time t."""
        th, w, push = self.trajectory.sample(t)
        self._last = (th, w, push)
        return SpringTerm(self.stiffness, self.damping, th, w, push)
