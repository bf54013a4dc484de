"""A simulated two-axis arm (yaw, pitch) implementing :class:`~encbilat.plant.ArmDriver`.

Per joint (DESIGN §3), integrated with semi-implicit Euler on fixed sub-steps (at least
``substeps_min`` = 20 per :meth:`SimulatedArm.advance` call and at most
``max_substep_s`` = 0.25 ms each), the current held over the call (ZOH):

.. math::

    J \\ddot\\theta = K i - f(\\theta, \\omega) - \\tau_e

with the *true* parameters (not the controller's nominal ones):

============  ==========================  ==========================
              yaw                          pitch
============  ==========================  ==========================
J             1.1e-3 kg m² (≈ 8.0 × J̄)    4.0e-4 kg m² (≈ 9.8 × J̄)
K             0.485 Nm/A (−3 % of K̄)       0.5208 Nm/A (+2 % of K̄)
f             cable spring + friction      gravity + friction
              (:data:`TRUE_F_YAW`)          (:data:`TRUE_F_PITCH`)
rated i       2.6 A                        4.7 A
range         −120° … 120°                 10° … 80°
============  ==========================  ==========================

The reflected inertia ≈ 8–10× nominal is what makes the seed's yaw loop stable at 20 ms
and reproduces its ±1°/±2° tracking (DESIGN §2). Encoders have 131072 counts/rev; end
stops (stiff walls) sit ``stop_margin`` (2°) outside the joint range. External torques
(an operator's hand, a block) are attached per joint (:mod:`encbilat.plant.terms`).

Example:
    >>> import math
    >>> from encbilat.plant import SimulatedArm
    >>> arm = SimulatedArm()
    >>> arm.enable()
    >>> arm.write_currents(0.0, 10.0)   # beyond the 4.7 A rating: clamped
    >>> arm.saturated
    (False, True)
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any

from encbilat.errors import ConfigError, DriverError
from encbilat.plant.driver import AXES, ArmLimits, JointLimits
from encbilat.plant.nonlinear import (
    TRUE_F_PITCH,
    TRUE_F_YAW,
    CableFrictionModel,
    FModel,
    GravityFrictionModel,
    ZeroModel,
)
from encbilat.plant.terms import ExternalTorque, SpringTerm, WallTerm

__all__ = [
    "DEFAULT_ARM",
    "ENCODER_COUNTS",
    "ArmParams",
    "JointPhysics",
    "SimulatedArm",
]

ENCODER_COUNTS = 131072
_atan = math.atan
_sin = math.sin


@dataclass(frozen=True, slots=True)
class JointPhysics:
    """True physics of one simulated joint (SI units).

    Attributes:
        inertia: true reflected inertia J (kg m²).
        torque_constant: true K (Nm/A).
        f: true nonlinear terms (a model from :mod:`encbilat.plant.nonlinear`).
        current_max: rated current, the amplifier's saturation (A).
        theta_min, theta_max: joint range (rad).
        theta0: initial angle (rad).
        omega_max: largest expected speed (rad/s), for signal bounds.
        tau_max: largest expected external torque (Nm), for signal bounds.
        stop_margin: end stops sit this far outside the range (rad).
        stop_stiffness, stop_damping: end-stop wall (Nm/rad, Nm s/rad).
    """

    inertia: float
    torque_constant: float
    f: FModel
    current_max: float
    theta_min: float
    theta_max: float
    theta0: float = 0.0
    omega_max: float = 6.0
    tau_max: float = 3.0
    stop_margin: float = math.radians(2.0)
    stop_stiffness: float = 50.0
    stop_damping: float = 0.5

    def __post_init__(self) -> None:
        for name in ("inertia", "torque_constant", "current_max", "omega_max", "tau_max",
                     "stop_stiffness"):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(
                    f"JointPhysics.{name}: expected a positive finite number, got {v!r}"
                )
        for name in ("theta_min", "theta_max", "theta0", "stop_margin", "stop_damping"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v)):
                raise ConfigError(f"JointPhysics.{name}: expected a finite number, got {v!r}")
        if not self.theta_min < self.theta_max:
            raise ConfigError(
                f"JointPhysics: theta_min ({self.theta_min}) must be < theta_max ({self.theta_max})"
            )
        if not self.theta_min <= self.theta0 <= self.theta_max:
            raise ConfigError(
                f"JointPhysics.theta0 ({self.theta0}) outside the range "
                f"[{self.theta_min}, {self.theta_max}]; fix: start inside the joint range"
            )
        if self.stop_margin < 0 or self.stop_damping < 0:
            raise ConfigError("JointPhysics: stop_margin and stop_damping must be >= 0")

    @property
    def limits(self) -> JointLimits:
        """This joint's :class:`~encbilat.plant.JointLimits`."""
        return JointLimits(self.theta_min, self.theta_max, self.current_max, self.omega_max,
                           self.tau_max)  # fmt: skip


@dataclass(frozen=True, slots=True)
class ArmParams:
    """Both joints plus integration settings."""

    yaw: JointPhysics
    pitch: JointPhysics
    encoder_counts: int = ENCODER_COUNTS
    substeps_min: int = 20
    max_substep_s: float = 2.5e-4

    def __post_init__(self) -> None:
        if not (isinstance(self.encoder_counts, int) and self.encoder_counts > 0):
            raise ConfigError(
                f"ArmParams.encoder_counts: expected int > 0, got {self.encoder_counts!r}"
            )
        if not (isinstance(self.substeps_min, int) and self.substeps_min >= 1):
            raise ConfigError(
                f"ArmParams.substeps_min: expected int >= 1, got {self.substeps_min!r}"
            )
        if not (math.isfinite(self.max_substep_s) and self.max_substep_s > 0):
            raise ConfigError(f"ArmParams.max_substep_s: expected > 0, got {self.max_substep_s!r}")

    def joint(self, axis: str) -> JointPhysics:
        """The true physics of one joint (``"yaw"`` or ``"pitch"``)."""
        if axis == "yaw":
            return self.yaw
        if axis == "pitch":
            return self.pitch
        raise ConfigError(f"axis: expected 'yaw' or 'pitch', got {axis!r}")

    def replace_joint(self, axis: str, **changes: Any) -> ArmParams:
        """A copy with one joint's fields changed."""
        joint: dict[str, Any] = {axis: replace(self.joint(axis), **changes)}
        return replace(self, **joint)

    @property
    def limits(self) -> ArmLimits:
        """The arm's :class:`~encbilat.plant.ArmLimits` (range, rated current)."""
        return ArmLimits(self.yaw.limits, self.pitch.limits)


#: The default simulated arm (see the module docstring's table).
DEFAULT_ARM = ArmParams(
    yaw=JointPhysics(
        inertia=1.1e-3, torque_constant=0.5 * 0.97, f=TRUE_F_YAW, current_max=2.6,
        theta_min=math.radians(-120.0), theta_max=math.radians(120.0), theta0=0.0,
    ),
    pitch=JointPhysics(
        inertia=4.0e-4, torque_constant=0.5106 * 1.02, f=TRUE_F_PITCH, current_max=4.7,
        theta_min=math.radians(10.0), theta_max=math.radians(80.0), theta0=math.radians(45.0),
    ),
)  # fmt: skip


def _f_coefficients(f: Any) -> tuple[float, ...] | None:
    """(lin, a_g, b_g, c_g, a_f, b_f, c_f, visc, const) of the unified inline form."""
    if isinstance(f, CableFrictionModel):
        return (f.a_c, 0.0, 0.0, 0.0, f.a_f, f.b_f, f.c_f, 0.0, f.b_c + f.d_f)
    if isinstance(f, GravityFrictionModel):
        return (0.0, f.a_g, f.b_g, f.c_g, f.a_f, f.b_f, f.c_f, f.d_f, f.e_f)
    if isinstance(f, ZeroModel):
        return (0.0,) * 9
    return None


@dataclass
class _Joint:
    phys: JointPhysics
    theta: float
    omega: float = 0.0
    current: float = 0.0
    saturated: bool = False
    externals: list[ExternalTorque] = field(default_factory=list)
    coeffs: tuple[float, ...] | None = None


class SimulatedArm:
    """A simulated two-axis arm; implements :class:`~encbilat.plant.ArmDriver`.

    Args:
        params: true physics (default :data:`DEFAULT_ARM`).
        externals: optional ``{"yaw": [...], "pitch": [...]}`` of
            :class:`~encbilat.plant.terms.ExternalTorque` objects (hands, blocks).
        theta0: optional initial angles (yaw, pitch), overriding ``params``.
    """

    def __init__(
        self,
        params: ArmParams | None = None,
        *,
        externals: dict[str, Iterable[ExternalTorque]] | None = None,
        theta0: tuple[float, float] | None = None,
    ) -> None:
        self.params = DEFAULT_ARM if params is None else params
        if not isinstance(self.params, ArmParams):
            raise ConfigError(f"params: expected ArmParams, got {type(self.params).__name__}")
        self._joints = [_Joint(self.params.yaw, self.params.yaw.theta0),
                        _Joint(self.params.pitch, self.params.pitch.theta0)]  # fmt: skip
        for j in self._joints:
            j.coeffs = _f_coefficients(j.phys.f)
        if theta0 is not None:
            for j, th in zip(self._joints, theta0, strict=True):
                j.theta = float(th)
        for axis, items in (externals or {}).items():
            for ext in items:
                self.attach(axis, ext)
        self._q = 2.0 * math.pi / self.params.encoder_counts
        self._enabled = False
        self._brake = False
        self.t = 0.0
        self._last_tau_e = [0.0, 0.0]

    # -- ArmDriver -------------------------------------------------------------------
    @property
    def limits(self) -> ArmLimits:
        """Joint range, rated current and expected speed/torque per joint."""
        return self.params.limits

    @property
    def enabled(self) -> bool:
        """Whether the (simulated) amplifiers are on."""
        return self._enabled

    @property
    def saturated(self) -> tuple[bool, bool]:
        """Whether the last write was clamped at the rated current, per joint."""
        return self._joints[0].saturated, self._joints[1].saturated

    def enable(self) -> None:
        """Servo on: currents written from now on drive the joints."""
        self._enabled = True

    def disable(self) -> None:
        """Zero current and servo off (idempotent, safe in any state)."""
        self._enabled = False
        for j in self._joints:
            j.current = 0.0
            j.saturated = False

    def close(self) -> None:
        """Disable the arm (idempotent)."""
        self.disable()

    def read_angles(self) -> tuple[float, float]:
        """Encoder angles (yaw, pitch) in rad, quantized to 131072 counts/rev."""
        q = self._q
        j0, j1 = self._joints
        return (math.floor(j0.theta / q + 0.5) * q, math.floor(j1.theta / q + 0.5) * q)

    def write_currents(self, i_yaw: float, i_pitch: float) -> None:
        """Command currents in A (clamped at the rated current), held until the next write."""
        if not self._enabled:
            raise DriverError("write_currents: the arm is disabled; fix: call enable() first")
        for j, i in zip(self._joints, (i_yaw, i_pitch)):
            i = float(i)
            if not math.isfinite(i):
                for jj in self._joints:
                    jj.current = 0.0
                raise DriverError(f"write_currents: non-finite current {i!r}; amplifiers zeroed")
            lim = j.phys.current_max
            if i > lim:
                j.current, j.saturated = lim, True
            elif i < -lim:
                j.current, j.saturated = -lim, True
            else:
                j.current, j.saturated = i, False

    def advance(self, dt: float) -> None:
        """Integrate the joint dynamics over dt seconds in fixed sub-steps (ZOH current)."""
        if not (dt > 0 and math.isfinite(dt)):
            raise DriverError(f"advance: expected dt > 0 s, got {dt!r}")
        p = self.params
        n = max(p.substeps_min, math.ceil(dt / p.max_substep_s - 1e-9))
        h = dt / n
        t = self.t
        if self._brake:
            for ext in (e for j in self._joints for e in j.externals):
                ext.terms(t)
        else:
            for idx, j in enumerate(self._joints):
                self._integrate(idx, j, n, h, t)
        self.t = t + dt

    # -- simulation extras -----------------------------------------------------------
    @property
    def brake(self) -> bool:
        """Holding brake: while engaged the joints are locked in place (ω = 0)."""
        return self._brake

    def set_brake(self, engaged: bool) -> None:
        """Engage or release the holding brake (the runner settles the controllers on it)."""
        self._brake = bool(engaged)
        if self._brake:
            for j in self._joints:
                j.omega = 0.0

    def attach(self, axis: str, ext: ExternalTorque) -> None:
        """Attach an external torque (hand, block) to a joint."""
        if axis not in AXES:
            raise ConfigError(f"attach: axis must be one of {AXES}, got {axis!r}")
        if not isinstance(ext, ExternalTorque):
            raise ConfigError(f"attach: expected an object with terms(t), got {type(ext)!r}")
        self._joints[AXES.index(axis)].externals.append(ext)

    def externals(self, axis: str) -> list[ExternalTorque]:
        """The external torques attached to a joint."""
        return list(self._joints[AXES.index(axis)].externals)

    def true_state(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """True (unquantized) ((θ_yaw, θ_pitch), (ω_yaw, ω_pitch))."""
        j0, j1 = self._joints
        return (j0.theta, j1.theta), (j0.omega, j1.omega)

    def set_state(
        self, theta: tuple[float, float], omega: tuple[float, float] = (0.0, 0.0)
    ) -> None:
        """Place the arm (tests, identification)."""
        for j, th, w in zip(self._joints, theta, omega, strict=True):
            j.theta, j.omega = float(th), float(w)

    @property
    def applied_currents(self) -> tuple[float, float]:
        """The currents held now (after saturation; 0 while disabled)."""
        return self._joints[0].current, self._joints[1].current

    @property
    def last_reaction(self) -> tuple[float, float]:
        """τ_e at the end of the last advance, per joint (Nm)."""
        return self._last_tau_e[0], self._last_tau_e[1]

    def _integrate(self, idx: int, j: _Joint, n: int, h: float, t: float) -> None:
        phys = j.phys
        ks = cs = P = 0.0
        walls: list[tuple[float, float, float, int]] = []
        for ext in j.externals:
            term = ext.terms(t)
            if term is None:
                continue
            if isinstance(term, SpringTerm):
                ks += term.k
                cs += term.c
                P += term.k * term.theta_target + term.c * term.omega_target + term.tau_ff
            elif isinstance(term, WallTerm):
                walls.append((term.theta_c, term.k, term.c, term.direction))
            else:
                raise DriverError(f"external torque returned an unknown term {term!r}")
        hi = phys.theta_max + phys.stop_margin
        lo = phys.theta_min - phys.stop_margin
        k_stop, c_stop = phys.stop_stiffness, phys.stop_damping
        Ki = phys.torque_constant * (j.current if self._enabled else 0.0)
        hJ = h / phys.inertia
        th, w = j.theta, j.omega
        co = j.coeffs
        fmodel = phys.f
        if co is not None:
            lin, ag, bg, cg, af, bf, cf, visc, const = co
        tau = 0.0
        for _ in range(n):
            if co is not None:
                tau = lin * th + const + af * _atan(bf * w + cf) + visc * w
                if ag != 0.0:
                    tau += ag * _sin(bg * th + cg)
            else:
                tau = fmodel(th, w)
            tau_e = ks * th + cs * w - P
            if th > hi:
                F = k_stop * (th - hi) + c_stop * w
                if F > 0.0:
                    tau_e += F
            elif th < lo:
                F = k_stop * (lo - th) - c_stop * w
                if F > 0.0:
                    tau_e -= F
            for thc, k, c, d in walls:
                pen = d * (th - thc)
                if pen > 0.0:
                    F = k * pen + c * d * w
                    if F > 0.0:
                        tau_e += d * F
            w += (Ki - tau - tau_e) * hJ
            th += w * h
        j.theta, j.omega = th, w
        self._last_tau_e[idx] = (
            ks * th
            + cs * w
            - P
            + sum(
                d * max(0.0, k * d * (th - thc) + c * d * w) if d * (th - thc) > 0 else 0.0
                for thc, k, c, d in walls
            )
        )
