"""A simulated N-joint arm implementing :class:`~encbilat.plant.ArmDriver`; the seed's
two-joint arm (yaw, pitch) is :data:`DEFAULT_ARM`, an :class:`ArmParams` of two
:class:`Joint` (joints are data: name, physics and limits, controller preset).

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

import numpy as np
import numpy.typing as npt

from encbilat.control.params import SEED_PITCH, SEED_YAW, ControllerParams
from encbilat.errors import ConfigError, DriverError
from encbilat.plant.driver import ArmLimits, JointLimits, current_vector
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
    "SEED_PITCH_JOINT",
    "SEED_YAW_JOINT",
    "ArmParams",
    "Joint",
    "JointKinematics",
    "JointMotion",
    "JointPhysics",
    "SimulatedArm",
    "default_kinematics",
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
class JointMotion:
    """How a scenario's operator moves one joint by default (a scenario may override it).

    Attributes:
        center_deg, amplitude_deg, freq_hz: the hand target's sine (degrees, Hz).
        hand_stiffness, hand_damping: the operator's grip (Nm/rad, Nm s/rad).
    """

    center_deg: float = 0.0
    amplitude_deg: float = 10.0
    freq_hz: float = 0.2
    hand_stiffness: float = 0.05
    hand_damping: float = 0.005


KINEMATIC_AXES = ("z", "pitch")
"""Rotation axes a joint may have: ``"z"`` about the parent frame's z (a yaw, positive
counter-clockwise seen from above) or ``"pitch"`` about the parent frame's −y (positive
raises the frame's +x; with ``sign = -1`` positive lowers it)."""


@dataclass(frozen=True, slots=True)
class JointKinematics:
    """Where a joint sits and how it turns (the 3D scene and the drag target use it).

    A joint's frame is its parent's frame (the previous joint's, or the arm's base for
    the first) translated by ``origin`` and then rotated by ``sign·θ`` about ``axis``;
    its link is drawn from its origin to the next joint's origin (or the arm's tool tip).

    Attributes:
        axis: ``"z"`` (about the parent z, positive CCW seen from above) or ``"pitch"``
            (about the parent −y, positive raises the +x link).
        sign: +1 or −1, multiplies θ (−1: positive θ turns the other way).
        origin: the joint frame's origin in the parent joint's frame, m.

    Examples:
        >>> JointKinematics("pitch", origin=(0.0, 0.0, 0.15)).origin
        (0.0, 0.0, 0.15)
    """

    axis: str = "z"
    sign: float = 1.0
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.axis not in KINEMATIC_AXES:
            raise ConfigError(f"kinematics.axis: expected one of {list(KINEMATIC_AXES)}, "
                              f"got {self.axis!r}")  # fmt: skip
        if isinstance(self.sign, bool) or self.sign not in (1, -1, 1.0, -1.0):
            raise ConfigError(f"kinematics.sign: expected +1 or -1, got {self.sign!r}")
        object.__setattr__(self, "sign", float(self.sign))
        object.__setattr__(self, "origin", _vec3("kinematics.origin", self.origin))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able form (inverse of :meth:`from_dict`)."""
        return {"axis": self.axis, "sign": self.sign, "origin": list(self.origin)}

    @classmethod
    def from_dict(cls, data: Any) -> JointKinematics:
        """From :meth:`to_dict`'s form.

        Raises:
            ConfigError: not an object, an unknown key or a bad value (named).
        """
        if not isinstance(data, dict):
            raise ConfigError(f"kinematics: expected an object, got {type(data).__name__}")
        unknown = set(data) - {"axis", "sign", "origin"}
        if unknown:
            raise ConfigError(f"kinematics: unknown field(s) {sorted(unknown)}")
        return cls(**data)


def _vec3(name: str, value: Any) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected three numbers [x, y, z] in m, got {value!r}"
                          ) from None  # fmt: skip
    if len(v) != 3 or not all(math.isfinite(x) for x in v) or any(
            isinstance(x, bool) for x in value):  # fmt: skip
        raise ConfigError(f"{name}: expected three finite numbers [x, y, z] in m, got {value!r}")
    return (v[0], v[1], v[2])


#: The seed's geometry (DESIGN §3): a 0.15 m yaw column, a 0.3 m pitch link.
SEED_COLUMN_M = 0.15
SEED_LINK_M = 0.3
SEED_YAW_KINEMATICS = JointKinematics("z")
SEED_PITCH_KINEMATICS = JointKinematics("pitch", origin=(0.0, 0.0, SEED_COLUMN_M))


def default_kinematics(index: int) -> JointKinematics:
    """The geometry of a joint that names none, by its place in the arm: the first turns
    about z at the base, the second pitches at the top of the seed's column, later ones
    pitch at the end of the previous (seed-length) link."""
    if index == 0:
        return SEED_YAW_KINEMATICS
    if index == 1:
        return SEED_PITCH_KINEMATICS
    return JointKinematics("pitch", origin=(SEED_LINK_M, 0.0, 0.0))


@dataclass(frozen=True, slots=True)
class Joint:
    """One joint of an arm, as data: its name, true physics (which include its limits),
    controller preset, default f̂ and default operator motion.

    Attributes:
        name: the joint's name (record columns are ``<field>_<name>``); a Python
            identifier, unique within an arm.
        physics: the simulated joint's true physics and limits (:class:`JointPhysics`).
        controller: the four-channel controller's nominal model and gains
            (:class:`~encbilat.control.params.ControllerParams`).
        f_hat: the f̂(θ, ω) the controller compensates when no identified model names
            this joint (None: no compensation).
        motion: the operator's default motion of this joint (:class:`JointMotion`).
        kinematics: where the joint sits and how it turns (:class:`JointKinematics`);
            None: by its place in the arm (:func:`default_kinematics`).
    """

    name: str
    physics: JointPhysics
    controller: ControllerParams
    f_hat: FModel | None = None
    motion: JointMotion = field(default_factory=JointMotion)
    kinematics: JointKinematics | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name.isidentifier()
                and self.name.islower()):  # fmt: skip
            raise ConfigError(
                f"Joint.name: expected a lower-case identifier such as 'elbow', got {self.name!r}"
            )
        if not isinstance(self.physics, JointPhysics):
            raise ConfigError(f"Joint {self.name}.physics: expected JointPhysics, "
                              f"got {type(self.physics).__name__}")  # fmt: skip
        if not isinstance(self.controller, ControllerParams):
            raise ConfigError(f"Joint {self.name}.controller: expected ControllerParams, "
                              f"got {type(self.controller).__name__}")  # fmt: skip
        if self.kinematics is not None and not isinstance(self.kinematics, JointKinematics):
            raise ConfigError(f"Joint {self.name}.kinematics: expected JointKinematics, "
                              f"got {type(self.kinematics).__name__}")  # fmt: skip

    @property
    def limits(self) -> JointLimits:
        """This joint's :class:`~encbilat.plant.JointLimits`."""
        return self.physics.limits


@dataclass(frozen=True, slots=True)
class ArmParams:
    """An arm: its joints (in order) plus integration settings.

    ``arm.joint("pitch")`` (or ``arm.pitch``) is a joint's :class:`JointPhysics`;
    ``arm.spec("pitch")`` is the whole :class:`Joint`. ``tool`` is the tool tip (end
    effector) in the last joint's frame, m (default: the end of the seed's 0.3 m link).
    """

    joints: tuple[Joint, ...]
    encoder_counts: int = ENCODER_COUNTS
    substeps_min: int = 20
    max_substep_s: float = 2.5e-4
    name: str = "arm"
    tool: tuple[float, float, float] = (SEED_LINK_M, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", tuple(self.joints))
        if not self.joints or not all(isinstance(j, Joint) for j in self.joints):
            raise ConfigError("ArmParams.joints: expected a non-empty sequence of Joint")
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names):
            raise ConfigError(f"ArmParams.joints: joint names must be distinct, got {names}")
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
        object.__setattr__(self, "tool", _vec3("ArmParams.tool", self.tool))

    @property
    def kinematics(self) -> tuple[JointKinematics, ...]:
        """Each joint's :class:`JointKinematics` (defaults filled in by position)."""
        return tuple(j.kinematics if j.kinematics is not None else default_kinematics(n)
                     for n, j in enumerate(self.joints))  # fmt: skip

    @property
    def names(self) -> tuple[str, ...]:
        """The joint names, in order (the record's and the driver's order)."""
        return tuple(j.name for j in self.joints)

    def __len__(self) -> int:
        return len(self.joints)

    def spec(self, axis: str) -> Joint:
        """The :class:`Joint` named ``axis``."""
        for j in self.joints:
            if j.name == axis:
                return j
        raise ConfigError(f"axis: expected one of {list(self.names)}, got {axis!r}")

    def joint(self, axis: str) -> JointPhysics:
        """The true physics of one joint (e.g. ``"yaw"``)."""
        return self.spec(axis).physics

    def __getattr__(self, name: str) -> JointPhysics:
        # arm.yaw / arm.pitch: a joint's physics by name
        if name.startswith("_") or name in ("joints", "name", "tool"):
            raise AttributeError(name)
        try:
            return self.joint(name)
        except ConfigError:
            raise AttributeError(f"ArmParams has no joint {name!r}") from None

    def replace_joint(self, axis: str, **changes: Any) -> ArmParams:
        """A copy with one joint's physics fields changed."""
        spec = self.spec(axis)
        new = replace(spec, physics=replace(spec.physics, **changes))
        return replace(self, joints=tuple(new if j.name == axis else j for j in self.joints))

    def with_joint(self, joint: Joint, *, name: str | None = None) -> ArmParams:
        """A copy with ``joint`` appended (the way to add a joint to a preset)."""
        return replace(self, joints=(*self.joints, joint),
                       name=name or f"{self.name}+{joint.name}")  # fmt: skip

    @property
    def controller_params(self) -> dict[str, ControllerParams]:
        """Joint name → controller preset."""
        return {j.name: j.controller for j in self.joints}

    @property
    def limits(self) -> ArmLimits:
        """The arm's :class:`~encbilat.plant.ArmLimits` (range, rated current)."""
        return ArmLimits(tuple(j.physics.limits for j in self.joints), names=self.names)


#: The seed's yaw joint (see the module docstring's table).
SEED_YAW_JOINT = Joint(
    "yaw",
    JointPhysics(
        inertia=1.1e-3, torque_constant=0.5 * 0.97, f=TRUE_F_YAW, current_max=2.6,
        theta_min=math.radians(-120.0), theta_max=math.radians(120.0), theta0=0.0,
    ),
    SEED_YAW, f_hat=TRUE_F_YAW,
    motion=JointMotion(0.0, 30.0, 0.25, 0.08, 0.008), kinematics=SEED_YAW_KINEMATICS,
)  # fmt: skip
#: The seed's pitch joint.
SEED_PITCH_JOINT = Joint(
    "pitch",
    JointPhysics(
        inertia=4.0e-4, torque_constant=0.5106 * 1.02, f=TRUE_F_PITCH, current_max=4.7,
        theta_min=math.radians(10.0), theta_max=math.radians(80.0), theta0=math.radians(45.0),
    ),
    SEED_PITCH, f_hat=TRUE_F_PITCH,
    motion=JointMotion(45.0, 20.0, 0.2, 0.03, 0.005), kinematics=SEED_PITCH_KINEMATICS,
)  # fmt: skip
#: The default simulated arm: the seed's two joints (yaw, pitch).
DEFAULT_ARM = ArmParams((SEED_YAW_JOINT, SEED_PITCH_JOINT), name="seed")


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
    """A simulated N-joint arm (default: the seed's yaw, pitch); implements
    :class:`~encbilat.plant.ArmDriver`.

    Args:
        params: the arm's joints and true physics (default :data:`DEFAULT_ARM`).
        externals: optional ``{"yaw": [...], ...}`` of
            :class:`~encbilat.plant.terms.ExternalTorque` objects (hands, blocks).
        theta0: optional initial angles (one per joint), overriding ``params``.
    """

    def __init__(
        self,
        params: ArmParams | None = None,
        *,
        externals: dict[str, Iterable[ExternalTorque]] | None = None,
        theta0: npt.ArrayLike | None = None,
    ) -> None:
        self.params = DEFAULT_ARM if params is None else params
        if not isinstance(self.params, ArmParams):
            raise ConfigError(f"params: expected ArmParams, got {type(self.params).__name__}")
        self.names = self.params.names
        self._joints = [_Joint(j.physics, j.physics.theta0) for j in self.params.joints]
        for j in self._joints:
            j.coeffs = _f_coefficients(j.phys.f)
        if theta0 is not None:
            th0 = np.asarray(theta0, dtype=np.float64).reshape(-1)
            if th0.shape[0] != len(self._joints):
                raise ConfigError(
                    f"theta0: expected {len(self._joints)} angles, got {th0.shape[0]}"
                )
            for j, th in zip(self._joints, th0.tolist()):
                j.theta = float(th)
        for axis, items in (externals or {}).items():
            for ext in items:
                self.attach(axis, ext)
        self._q = 2.0 * math.pi / self.params.encoder_counts
        self._enabled = False
        self._brake = False
        self.t = 0.0
        self._last_tau_e = [0.0] * len(self._joints)
        self._limits = self.params.limits

    # -- ArmDriver -------------------------------------------------------------------
    @property
    def limits(self) -> ArmLimits:
        """Joint range, rated current and expected speed/torque per joint."""
        return self._limits

    @property
    def enabled(self) -> bool:
        """Whether the (simulated) amplifiers are on."""
        return self._enabled

    @property
    def saturated(self) -> tuple[bool, ...]:
        """Whether the last write was clamped at the rated current, per joint."""
        return tuple([j.saturated for j in self._joints])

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

    def read_angles(self) -> npt.NDArray[np.float64]:
        """Encoder angles in rad (joint order), quantized to 131072 counts/rev."""
        q = self._q
        return np.array([math.floor(j.theta / q + 0.5) * q for j in self._joints])

    def write_currents(self, i: npt.ArrayLike, *more: float) -> None:
        """Command currents in A (an array over the joints, or one float per joint;
        clamped at the rated current), held until the next write."""
        if not self._enabled:
            raise DriverError("write_currents: the arm is disabled; fix: call enable() first")
        for j, c in zip(self._joints, current_vector(len(self._joints), i, more)):
            if not math.isfinite(c):
                for jj in self._joints:
                    jj.current = 0.0
                raise DriverError(f"write_currents: non-finite current {c!r}; amplifiers zeroed")
            lim = j.phys.current_max
            if c > lim:
                j.current, j.saturated = lim, True
            elif c < -lim:
                j.current, j.saturated = -lim, True
            else:
                j.current, j.saturated = c, False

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

    def _index(self, axis: str, what: str) -> int:
        if axis not in self.names:
            raise ConfigError(f"{what}: axis must be one of {self.names}, got {axis!r}")
        return self.names.index(axis)

    def attach(self, axis: str, ext: ExternalTorque) -> None:
        """Attach an external torque (hand, block) to a joint."""
        idx = self._index(axis, "attach")
        if not isinstance(ext, ExternalTorque):
            raise ConfigError(f"attach: expected an object with terms(t), got {type(ext)!r}")
        self._joints[idx].externals.append(ext)

    def externals(self, axis: str) -> list[ExternalTorque]:
        """The external torques attached to a joint."""
        return list(self._joints[self._index(axis, "externals")].externals)

    def true_state(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """True (unquantized) ((θ per joint), (ω per joint))."""
        return tuple([j.theta for j in self._joints]), tuple([j.omega for j in self._joints])

    def set_state(self, theta: npt.ArrayLike, omega: npt.ArrayLike | None = None) -> None:
        """Place the arm (tests, identification); ω defaults to 0."""
        th = np.asarray(theta, dtype=np.float64).reshape(-1)
        w = np.zeros(len(self._joints)) if omega is None else \
            np.asarray(omega, dtype=np.float64).reshape(-1)
        if th.shape[0] != len(self._joints) or w.shape[0] != len(self._joints):
            raise ConfigError(f"set_state: expected {len(self._joints)} angles and speeds")
        for j, a, b in zip(self._joints, th.tolist(), w.tolist()):
            j.theta, j.omega = a, b

    @property
    def applied_currents(self) -> tuple[float, ...]:
        """The currents held now (after saturation; 0 while disabled)."""
        return tuple([j.current for j in self._joints])

    @property
    def last_reaction(self) -> tuple[float, ...]:
        """τ_e at the end of the last advance, per joint (Nm)."""
        return tuple(self._last_tau_e)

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
        if co is not None and not walls:
            # the common case (an inline f, no contact wall), with the loop-invariant
            # branches taken out of the sub-step loop; the same operations in the same order
            lin, ag, bg, cg, af, bf, cf, visc, const = co
            grav = ag != 0.0
            for _ in range(n):
                tau = lin * th + const + af * _atan(bf * w + cf) + visc * w
                if grav:
                    tau += ag * _sin(bg * th + cg)
                tau_e = ks * th + cs * w - P
                if th > hi:
                    F = k_stop * (th - hi) + c_stop * w
                    if F > 0.0:
                        tau_e += F
                elif th < lo:
                    F = k_stop * (lo - th) - c_stop * w
                    if F > 0.0:
                        tau_e -= F
                w += (Ki - tau - tau_e) * hJ
                th += w * h
            j.theta, j.omega = th, w
            self._last_tau_e[idx] = ks * th + cs * w - P
            return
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
