"""Controller parameters of one joint and the seed's presets (seed Table II).

Example:
    >>> from encbilat.control.params import SEED_YAW, ControllerParams
    >>> SEED_YAW.K_p, SEED_YAW.J_nom
    (300.0, 0.000137)
    >>> ControllerParams(J_nom=1e-4, K_nom=0.5, K_p=100, K_d=20).g_p
    200.0
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Protocol

from encbilat.errors import ConfigError

__all__ = ["CONTROLLER_PARAMS", "F_MAX", "SEED_PITCH", "SEED_YAW", "ControllerParams",
           "SignalLimits", "check_period", "signal_bound_kwargs"]


def _positive(name: str, value: Any, owner: str = "ControllerParams") -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(
            f"{owner}.{name}: expected a positive finite number, got {value!r}; "
            "pass a float such as 1.0"
        ) from None
    if not math.isfinite(v) or v <= 0.0:
        raise ConfigError(
            f"{owner}.{name}: expected a positive finite number, got {v!r}; fix: use a value > 0"
        )
    return v


def check_period(T: Any, name: str = "T") -> float:
    """Validate a sampling period in seconds (positive, finite, at most 1 s).

    Raises:
        ConfigError: the period is not a positive finite number of at most 1 s.
    """
    v = _positive(name, T, owner="period")
    if v > 1.0:
        raise ConfigError(
            f"period.{name}: expected a sampling period in seconds (0 < T <= 1), got {v!r}; "
            "fix: give the period in seconds, e.g. 0.02 for 20 ms"
        )
    return v


@dataclass(frozen=True, slots=True)
class ControllerParams:
    """Nominal plant model and gains of one joint's four-channel controller.

    All values must be positive and finite (checked on construction).

    Attributes:
        J_nom: nominal inertia J̄ in kg m² (the controller's model, not the true arm).
        K_nom: nominal torque constant K̄ in Nm/A.
        K_p: position P gain in 1/s².
        K_d: position D gain in 1/s.
        K_f: force P gain (dimensionless).
        g_p: pseudo-derivative cut-off in rad/s.
        g_d: DOB cut-off in rad/s.
        g_r: RFOB cut-off in rad/s.
    """

    J_nom: float
    K_nom: float
    K_p: float
    K_d: float
    K_f: float = 1.0
    g_p: float = 200.0
    g_d: float = 100.0
    g_r: float = 100.0

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _positive(f.name, getattr(self, f.name)))

    def to_dict(self) -> dict[str, float]:
        """The parameters as a JSON-able dict (inverse of :meth:`from_dict`)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ControllerParams:
        """Build from a dict; unknown keys are refused with the list of valid ones."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(
                f"ControllerParams: unknown field(s) {unknown}; expected a subset of "
                f"{sorted(names)}"
            )
        return cls(**data)

    def replace(self, **changes: float) -> ControllerParams:
        """A copy with some fields changed (validated again)."""
        data = self.to_dict()
        data.update(changes)
        return ControllerParams.from_dict(data)


#: Seed Table II, yaw axis (J̄ = 1.37e-4 kg m², K̄ = 0.5 Nm/A, K_p = K_d = 300).
SEED_YAW = ControllerParams(J_nom=1.37e-4, K_nom=0.5, K_p=300.0, K_d=300.0)
#: Seed Table II, pitch axis (J̄ = 4.1e-5 kg m², K̄ = 0.5106 Nm/A, K_p = 120, K_d = 80).
SEED_PITCH = ControllerParams(J_nom=4.1e-5, K_nom=0.5106, K_p=120.0, K_d=80.0)


#: Controller parameters per joint of the seed's arm (seed Table II): the one preset both
#: runners, the overflow preflight and the benchmarks use.
CONTROLLER_PARAMS: dict[str, ControllerParams] = {"yaw": SEED_YAW, "pitch": SEED_PITCH}


#: Largest |f̂(θ, ω)| in Nm the bounds assume (the fitted friction/gravity models stay
#: well below it on the seed's arm; a model that can exceed it must raise it).
F_MAX = 2.0


class SignalLimits(Protocol):
    """What the bounds need of one joint's limits (``plant.driver.JointLimits`` has it)."""

    @property
    def theta_min(self) -> float:
        """Lower joint limit (rad)."""
        ...

    @property
    def theta_max(self) -> float:
        """Upper joint limit (rad)."""
        ...

    @property
    def current_max(self) -> float:
        """Drive current limit (A)."""
        ...

    @property
    def omega_max(self) -> float:
        """Largest joint speed (rad/s)."""
        ...

    @property
    def tau_max(self) -> float:
        """Largest external torque estimate (Nm)."""
        ...


def signal_bound_kwargs(limits: SignalLimits, f_max: float = F_MAX) -> dict[str, Any]:
    """Keyword arguments of :func:`~encbilat.control.signal_bounds` for these limits.

    The current state is the *commanded* (unsaturated) current, so it is bounded by four
    times the drive's limit.
    """
    return {
        "theta_range": (float(limits.theta_min), float(limits.theta_max)),
        "current_max": 4.0 * float(limits.current_max),
        "omega_max": float(limits.omega_max),
        "tau_max": float(limits.tau_max),
        "f_max": float(f_max),
    }
