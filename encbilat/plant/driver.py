"""The hardware driver protocol: what a control node needs from an arm.

A node talks to its arm only through :class:`ArmDriver`, so the same loop drives the
simulated arm (:class:`encbilat.plant.SimulatedArm`), a remote simulated arm, or a real
two-axis arm (servo amplifiers in current mode + encoder counter board).

Contract
--------

An arm has N joints, named and ordered by ``limits.names`` (the seed's arm:
``("yaw", "pitch")``). Angles and currents are arrays in that order. Units are SI:
angles in rad, speeds in rad/s, currents in A.

``limits`` → :class:`ArmLimits`
    Per joint: the software joint range, the rated current (the amplifier's saturation)
    and the largest expected speed. Constant for the driver's life.
``enable()`` / ``disable()`` / ``enabled``
    ``enable()`` energizes the amplifiers (servo-on). ``disable()`` commands zero
    current and turns them off; it is idempotent and must be safe to call from any state,
    including after a fault (it is what the safety layer calls).
``read_angles() -> ndarray`` (one angle per joint)
    The latest encoder angles (quantized to the encoder resolution, 131072 counts/rev on
    the seed's motors). Never blocks for long; raises :class:`~encbilat.errors.DriverError`
    if the encoder cannot be read.
``write_currents(i)`` (an array over the joints; ``write_currents(i_yaw, i_pitch)`` too)
    Command motor currents, held until the next write (zero-order hold). Values beyond
    ±rated current are clamped by the driver (as the amplifier would) and reported by
    ``saturated``. Raises :class:`~encbilat.errors.DriverError` when not enabled or on
    non-finite input (the amplifier is then left at zero current).
``saturated -> (bool, ...)``
    Whether the last write was clamped, per joint.
``advance(dt)``
    Let dt seconds of plant time pass. A simulated arm integrates its dynamics over dt;
    a hardware driver returns immediately, since time passes by itself. This is what lets
    the same node loop drive both (lock-step trials call it; the real-time loop calls it
    and then sleeps until the next period).
``close()``
    Disable and release the hardware (idempotent).

Example:
    >>> from encbilat.plant import SimulatedArm, ArmDriver
    >>> arm = SimulatedArm()
    >>> isinstance(arm, ArmDriver)
    True
    >>> arm.enable(); arm.write_currents(0.0, 0.9); arm.advance(0.02)
    >>> len(arm.read_angles())
    2
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from encbilat.control.params import F_MAX, signal_bound_kwargs
from encbilat.errors import ConfigError, DriverError

__all__ = ["AXES", "PREROLL_S", "ArmDriver", "ArmLimits", "BrakedArm", "JointLimits",
           "OperatorTargetArm", "SimulationFlag", "current_vector"]

AXES: tuple[str, str] = ("yaw", "pitch")


#: Servo-on settling time on the brakes before t = 0 (s): both runners hold the arms on
#: their brakes this long while the observers converge.
PREROLL_S = 0.5


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Limits of one joint.

    Attributes:
        theta_min, theta_max: software joint range in rad.
        current_max: rated current (saturation) in A.
        omega_max: largest expected speed in rad/s (used for signal bounds).
        tau_max: largest expected external torque in Nm (used for signal bounds).
    """

    theta_min: float
    theta_max: float
    current_max: float
    omega_max: float = 6.0
    tau_max: float = 3.0

    def __post_init__(self) -> None:
        for name in ("theta_min", "theta_max", "current_max", "omega_max", "tau_max"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"JointLimits.{name}: expected a finite number, got {v!r}")
        if not self.theta_min < self.theta_max:
            raise ConfigError(
                f"JointLimits: theta_min ({self.theta_min}) must be < theta_max ({self.theta_max})"
            )
        for name in ("current_max", "omega_max", "tau_max"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"JointLimits.{name}: must be > 0, got {getattr(self, name)}")

    def signal_bound_kwargs(self, f_max: float = F_MAX) -> dict[str, Any]:
        """Keyword arguments for :func:`encbilat.control.signal_bounds` from these limits
        (:func:`encbilat.control.params.signal_bound_kwargs`)."""
        return signal_bound_kwargs(self, f_max)


@dataclass(frozen=True, slots=True)
class ArmLimits:
    """Limits of every joint of an arm, in the arm's joint order.

    ``limits["pitch"]``, ``limits.pitch`` and iteration (``for name, lim in limits.items()``)
    all work; the seed arm's ``ArmLimits(yaw, pitch)`` still builds a two-joint one.
    """

    joints: tuple[JointLimits, ...]
    names: tuple[str, ...] = AXES

    def __init__(self, *joints: JointLimits | tuple[JointLimits, ...],
                 names: tuple[str, ...] | None = None) -> None:  # fmt: skip
        # ArmLimits(yaw, pitch) or ArmLimits((j0, j1, j2), names=(...))
        flat: tuple[Any, ...] = tuple(joints[0]) if (
            len(joints) == 1 and isinstance(joints[0], tuple | list)) else joints
        names = AXES if names is None else tuple(names)
        if len(names) != len(flat) or len(set(names)) != len(names):
            raise ConfigError(
                f"ArmLimits: {len(flat)} joint limits for the names {list(names)}; "
                "fix: one JointLimits per distinct joint name"
            )
        for j in flat:
            if not isinstance(j, JointLimits):
                raise ConfigError(f"ArmLimits: expected JointLimits, got {type(j).__name__}")
        object.__setattr__(self, "joints", flat)
        object.__setattr__(self, "names", names)

    def __getitem__(self, axis: str) -> JointLimits:
        try:
            return self.joints[self.names.index(axis)]
        except ValueError:
            raise KeyError(f"axis: expected one of {list(self.names)}, got {axis!r}") from None

    def __getattr__(self, name: str) -> JointLimits:
        if name.startswith("_") or name in ("joints", "names"):
            raise AttributeError(name)
        try:
            return self[name]
        except KeyError:
            raise AttributeError(f"ArmLimits has no joint {name!r}") from None

    def __len__(self) -> int:
        return len(self.joints)

    def items(self) -> list[tuple[str, JointLimits]]:
        """(joint name, limits) pairs in joint order."""
        return list(zip(self.names, self.joints))


@runtime_checkable
class BrakedArm(Protocol):
    """A driver with a holding brake (the simulated arm; a real arm's brake relay)."""

    def set_brake(self, engaged: bool) -> None:
        """Engage (True) or release (False) the holding brake."""
        ...


@runtime_checkable
class OperatorTargetArm(Protocol):
    """A driver whose operator can be steered (the simulated arm's interactive hand:
    the scene's dragged target, one angle per joint in the arm's order)."""

    def set_operator_target(self, theta: Any) -> None:
        """Move the operator's hand target to ``theta`` (rad, one per joint)."""
        ...


@runtime_checkable
class SimulationFlag(Protocol):
    """A driver that says whether its plant is a simulation (``simulated``): a simulated
    plant pauses with the process that steps it, real hardware moves on. A driver
    without the flag is taken as simulated (the node then advances it every period)."""

    simulated: bool


@runtime_checkable
class ArmDriver(Protocol):
    """An N-joint arm: read angles, write currents, enable/disable, limits, advance."""

    @property
    def limits(self) -> ArmLimits:
        """Per-joint limits (``limits.names``: the joint order), constant for the driver's life."""
        ...

    @property
    def enabled(self) -> bool:
        """Whether the amplifiers are on."""
        ...

    @property
    def saturated(self) -> tuple[bool, ...]:
        """Whether the last write was clamped, per joint."""
        ...

    def enable(self) -> None:
        """Servo on."""
        ...

    def disable(self) -> None:
        """Zero current and servo off; idempotent and safe after a fault."""
        ...

    def read_angles(self) -> npt.NDArray[np.float64]:
        """The latest encoder angles in rad, one per joint (joint order)."""
        ...

    def write_currents(self, i: npt.ArrayLike, *more: float) -> None:
        """Command currents in A (an array over the joints), held until the next write."""
        ...

    def advance(self, dt: float) -> None:
        """Let dt seconds of plant time pass (hardware: return at once)."""
        ...

    def close(self) -> None:
        """Disable and release the hardware (idempotent)."""
        ...


def current_vector(n: int, i: npt.ArrayLike, more: tuple[float, ...]) -> list[float]:
    """``write_currents``' arguments as n floats: one array over the joints, or (the seed's
    two-joint call) one float per joint.

    Raises:
        DriverError: the number of currents is not the number of joints.
    """
    if more:
        vals = [float(i), *(float(v) for v in more)]  # type: ignore[arg-type]
    elif type(i) is list or type(i) is tuple:
        # the Side's per-period call: floats already, no array round trip
        vals = list(map(float, i))
    else:
        a = np.asarray(i, dtype=np.float64).reshape(-1)
        vals = a.tolist()
    if len(vals) != n:
        raise DriverError(f"write_currents: expected {n} currents (one per joint), got {len(vals)}")
    return vals
