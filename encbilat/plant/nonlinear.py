"""Models of the nonlinear terms f(θ, ω) (cable spring, gravity, friction), seed §III-C.

Two typed, JSON-serializable forms (θ in rad, ω in rad/s, f in Nm; f is part of the
disturbance τ_d, so a positive f opposes positive motion):

.. math::

    f_{yaw} = a_c \\theta + b_c + a_f \\arctan(b_f \\omega + c_f) + d_f

    f_{pitch} = a_g \\sin(b_g \\theta + c_g) + a_f \\arctan(b_f \\omega + c_f) + d_f \\omega + e_f

Presets:

- :data:`TRUE_F_YAW`, :data:`TRUE_F_PITCH` — the simulated arm's true terms (odd-symmetric
  friction: c_f = 0 and no constant friction offset; gravity −0.05 Nm · cos θ, a hanging link).
- :data:`SEED_F_YAW`, :data:`SEED_F_PITCH` — the seed's Table II coefficients, literally
  (one-sided fits with unstated units; b_g ≈ 0.0189 suggests θ in degrees). Not a default.
- :data:`ZERO_F` — f ≡ 0.

Example:
    >>> from encbilat.plant.nonlinear import CableFrictionModel, model_from_json
    >>> m = CableFrictionModel(a_c=0.06, b_c=0.01, a_f=0.03, b_f=40.0)
    >>> round(m(0.0, 0.0), 6)
    0.01
    >>> model_from_json(m.to_json()) == m
    True
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from encbilat.errors import ConfigError

__all__ = [
    "COEFFICIENT_RANGES",
    "JOINT_FORMS",
    "SEED_F_PITCH",
    "SEED_F_YAW",
    "TRUE_F_PITCH",
    "TRUE_F_YAW",
    "ZERO_F",
    "CableFrictionModel",
    "FModel",
    "GravityFrictionModel",
    "ZeroModel",
    "check_joint_coefficients",
    "check_model_coefficients",
    "coefficients_form",
    "model_from_dict",
    "model_from_json",
    "seed_shape_missing",
]

_atan = math.atan
_sin = math.sin


class _Base:
    form: ClassVar[str]

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise ConfigError(
                    f"{type(self).__name__}.{f.name}: expected a finite number, got {v!r}"
                ) from None
            if not math.isfinite(fv):
                raise ConfigError(
                    f"{type(self).__name__}.{f.name}: expected a finite number, got {fv!r}"
                )
            object.__setattr__(self, f.name, fv)

    def to_dict(self) -> dict[str, Any]:
        """``{"form": ..., <coefficients>}``, the JSON form (see :func:`model_from_dict`)."""
        return {"form": self.form, **asdict(self)}  # type: ignore[call-overload]

    def to_json(self) -> str:
        """The model as a JSON string."""
        return json.dumps(self.to_dict(), sort_keys=True)

    def coefficients(self) -> dict[str, float]:
        """Coefficient name → value."""
        return asdict(self)  # type: ignore[call-overload]

    def evaluate(self, theta: npt.ArrayLike, omega: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Vectorized f(θ, ω) over numpy arrays."""
        raise NotImplementedError


@dataclass(frozen=True, slots=True)
class CableFrictionModel(_Base):
    """Yaw form: ``f = a_c θ + b_c + a_f atan(b_f ω + c_f) + d_f``."""

    form: ClassVar[str] = "cable_friction"
    a_c: float = 0.0
    b_c: float = 0.0
    a_f: float = 0.0
    b_f: float = 1.0
    c_f: float = 0.0
    d_f: float = 0.0

    def __call__(self, theta: float, omega: float) -> float:
        return (
            self.a_c * theta + self.b_c + self.a_f * _atan(self.b_f * omega + self.c_f) + self.d_f
        )

    def evaluate(self, theta: npt.ArrayLike, omega: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """f(θ, ω) = a_c θ + b_c + a_f atan(b_f ω + c_f) + d_f, element-wise."""
        th, w = np.asarray(theta, float), np.asarray(omega, float)
        return self.a_c * th + self.b_c + self.a_f * np.arctan(self.b_f * w + self.c_f) + self.d_f


@dataclass(frozen=True, slots=True)
class GravityFrictionModel(_Base):
    """Pitch form: ``f = a_g sin(b_g θ + c_g) + a_f atan(b_f ω + c_f) + d_f ω + e_f``."""

    form: ClassVar[str] = "gravity_friction"
    a_g: float = 0.0
    b_g: float = 1.0
    c_g: float = 0.0
    a_f: float = 0.0
    b_f: float = 1.0
    c_f: float = 0.0
    d_f: float = 0.0
    e_f: float = 0.0

    def __call__(self, theta: float, omega: float) -> float:
        return (
            self.a_g * _sin(self.b_g * theta + self.c_g)
            + self.a_f * _atan(self.b_f * omega + self.c_f)
            + self.d_f * omega
            + self.e_f
        )

    def evaluate(self, theta: npt.ArrayLike, omega: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """f(θ, ω) = a_g sin(b_g θ + c_g) + a_f atan(b_f ω + c_f) + d_f ω + e_f."""
        th, w = np.asarray(theta, float), np.asarray(omega, float)
        return (
            self.a_g * np.sin(self.b_g * th + self.c_g)
            + self.a_f * np.arctan(self.b_f * w + self.c_f)
            + self.d_f * w
            + self.e_f
        )


@dataclass(frozen=True, slots=True)
class ZeroModel(_Base):
    """f ≡ 0 (no compensation)."""

    form: ClassVar[str] = "zero"

    def __call__(self, theta: float, omega: float) -> float:
        return 0.0

    def evaluate(self, theta: npt.ArrayLike, omega: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """f(θ, ω) = 0, element-wise."""
        return np.zeros(np.broadcast(np.asarray(theta), np.asarray(omega)).shape)


FModel = CableFrictionModel | GravityFrictionModel | ZeroModel
_FORMS: dict[str, type] = {
    "cable_friction": CableFrictionModel,
    "gravity_friction": GravityFrictionModel,
    "zero": ZeroModel,
}


def model_from_dict(data: dict[str, Any]) -> FModel:
    """Inverse of ``to_dict``: ``{"form": "cable_friction"|"gravity_friction"|"zero", ...}``."""
    if not isinstance(data, dict) or "form" not in data:
        raise ConfigError(
            f"f model: expected a dict with a 'form' key ({sorted(_FORMS)}), got {data!r}"
        )
    form = data["form"]
    cls = _FORMS.get(form)
    if cls is None:
        raise ConfigError(f"f model: unknown form {form!r}; expected one of {sorted(_FORMS)}")
    coeffs = {k: v for k, v in data.items() if k != "form"}
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(coeffs) - names)
    if unknown:
        raise ConfigError(
            f"f model {form!r}: unknown coefficient(s) {unknown}; expected {sorted(names)}"
        )
    return cls(**coeffs)  # type: ignore[no-any-return]


def model_from_json(text: str) -> FModel:
    """Parse a model from its JSON string."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"f model: invalid JSON ({exc})") from exc
    return model_from_dict(data)


#: The simulated arm's true yaw terms: cable spring 0.06 Nm/rad with 0.01 Nm pretension,
#: Coulomb-like friction 0.015·atan(40 ω) (≤ 0.024 Nm), odd-symmetric.
TRUE_F_YAW = CableFrictionModel(a_c=0.06, b_c=0.01, a_f=0.015, b_f=40.0, c_f=0.0, d_f=0.0)
#: The simulated arm's true pitch terms: gravity −0.05·cos θ Nm (θ = the link's angle
#: below the horizontal: the link hangs, gravity pulls it toward 90°; a 51 g mass at 0.1 m,
#: consistent with the reflected inertia 4e-4 kg m²), friction 0.005·atan(50 ω) + 0.01 ω,
#: odd-symmetric. (A link *above* the horizontal is a negative stiffness a_g sin θ that the
#: seed's PD + DOB differential mode resists only up to ≈ J̄(K_p + g_d K_d) ≈ 0.33 Nm/rad,
#: less at T = 20 ms; the seed's 0.47 Nm there makes the simulated pitch loop unstable.)
TRUE_F_PITCH = GravityFrictionModel(
    a_g=0.05, b_g=1.0, c_g=-math.pi / 2, a_f=0.005, b_f=50.0, c_f=0.0, d_f=0.01, e_f=0.0
)
#: Seed Table II yaw coefficients, literally.
SEED_F_YAW = CableFrictionModel(a_c=0.0009979, b_c=0.03152, a_f=0.05736, b_f=12.98, c_f=1.275,
                                d_f=0.7802)  # fmt: skip
#: Seed Table II pitch coefficients, literally.
SEED_F_PITCH = GravityFrictionModel(a_g=0.4696, b_g=0.01893, c_g=1.575, a_f=0.009764, b_f=-1197.0,
                                    c_f=0.0, d_f=0.05194, e_f=0.003254)  # fmt: skip
#: No nonlinear terms.
ZERO_F = ZeroModel()


JOINT_FORMS: dict[str, str] = {"yaw": "cable_friction", "pitch": "gravity_friction"}
"""The seed joints' f̂ forms (§III-C): the form a stored ``yaw``/``pitch`` entry without a
``"form"`` key takes (models stored before any arm could have other joints)."""

COEFFICIENT_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    # Physically meaningful bounds, generous around the arm's scale (rated torque ≈ 1.3 Nm
    # yaw, 2.4 Nm pitch); the seed's one-sided fits (b_f = −1197, b_g in 1/deg) fit inside.
    "cable_friction": {
        "a_c": (-10.0, 10.0),      # Nm/rad, cable spring
        "b_c": (-5.0, 5.0),        # Nm, pretension
        "a_f": (-5.0, 5.0),        # Nm, friction amplitude
        "b_f": (-1e4, 1e4),        # s/rad, friction steepness
        "c_f": (-100.0, 100.0),    # friction offset (atan argument)
        "d_f": (-5.0, 5.0),        # Nm, constant offset
    },
    "gravity_friction": {
        "a_g": (-10.0, 10.0),      # Nm, gravity amplitude
        "b_g": (-100.0, 100.0),    # per rad (or per degree in the seed's table)
        "c_g": (-10.0, 10.0),      # rad, phase
        "a_f": (-5.0, 5.0),        # Nm
        "b_f": (-1e4, 1e4),        # s/rad
        "c_f": (-100.0, 100.0),
        "d_f": (-10.0, 10.0),      # Nm s/rad, viscous friction
        "e_f": (-5.0, 5.0),        # Nm, constant offset
    },
}
"""Declared range (inclusive) of every coefficient of each form."""


def coefficients_form(joint: str, coeffs: Any) -> str:
    """The form of one joint's stored coefficients: their ``"form"`` key, else (the
    form-less seed shape) :data:`JOINT_FORMS` of a ``yaw``/``pitch`` joint.

    Raises:
        ConfigError: naming ``coefficients.<joint>[.form]``: a bad joint name, not an
            object, an unknown form, or no form on a joint other than yaw/pitch.
    """
    if not (isinstance(joint, str) and joint.isidentifier() and joint.islower()):
        # the rule of Joint.name: a model's joints must be able to name an arm's joints
        raise ConfigError(f"coefficients.{joint}: a joint name is a lower-case identifier "
                          f"such as 'elbow', got {joint!r}")
    if not isinstance(coeffs, dict):
        raise ConfigError(f"coefficients.{joint}: expected an object of coefficients")
    if "form" not in coeffs:
        if joint in JOINT_FORMS:
            return JOINT_FORMS[joint]
        raise ConfigError(f"coefficients.{joint}.form: missing; name the joint's form, one "
                          f"of {sorted(COEFFICIENT_RANGES)} (only {sorted(JOINT_FORMS)} may "
                          "omit it: they take the seed's forms)")
    form = coeffs["form"]
    if form not in COEFFICIENT_RANGES:
        raise ConfigError(f"coefficients.{joint}.form: unknown form {form!r}; expected one of "
                          f"{sorted(COEFFICIENT_RANGES)}")
    return str(form)


def seed_shape_missing(coefficients: Mapping[str, Any]) -> str | None:
    """The seed joint a model in the seed's form-less shape lacks: such a model (a ``yaw``
    or ``pitch`` entry without ``"form"``) has both, as every model had before arms could
    have other joints. None: the model is complete or not of that shape.

    Example:
        >>> seed_shape_missing({"yaw": {"a_c": 0.1}}), seed_shape_missing({"elbow": {}})
        ('pitch', None)
    """
    if any(isinstance(coefficients.get(j), dict) and "form" not in coefficients[j]
           for j in JOINT_FORMS):  # fmt: skip
        for j in JOINT_FORMS:
            if j not in coefficients:
                return j
    return None


def check_joint_coefficients(joint: str, coeffs: Any) -> FModel:
    """Validate one joint's coefficients by their form (finite, complete, in range);
    returns the model. The form is ``coeffs["form"]`` (see :func:`coefficients_form`).

    Raises:
        ConfigError: naming ``coefficients.<joint>[.<name>]`` and what is expected.

    Examples:
        >>> check_joint_coefficients("yaw", TRUE_F_YAW.coefficients()) == TRUE_F_YAW
        True
        >>> check_joint_coefficients("elbow", TRUE_F_PITCH.to_dict()) == TRUE_F_PITCH
        True
        >>> check_joint_coefficients("yaw", {"a_c": 0.1})  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        encbilat.errors.ConfigError: coefficients.yaw: missing coefficient(s) ['a_f', ...
    """
    form = coefficients_form(joint, coeffs)
    ranges = COEFFICIENT_RANGES[form]
    given = {k: v for k, v in coeffs.items() if k != "form"}
    unknown = sorted(set(given) - set(ranges))
    if unknown:
        raise ConfigError(f"coefficients.{joint}: unknown coefficient(s) {unknown} of form "
                          f"{form!r}; expected {sorted(ranges)}")
    missing = sorted(set(ranges) - set(given))
    if missing:
        raise ConfigError(f"coefficients.{joint}: missing coefficient(s) {missing}; a "
                          f"{form!r} model needs all of {sorted(ranges)}")
    for name, (lo, hi) in ranges.items():
        v = given[name]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"coefficients.{joint}.{name}: expected a finite number, got {v!r}")
        if not lo <= v <= hi:
            raise ConfigError(f"coefficients.{joint}.{name}: {v!r} is outside the declared "
                              f"range [{lo:g}, {hi:g}]")
    return model_from_dict({"form": form, **given})


def check_model_coefficients(coefficients: Any) -> dict[str, FModel]:
    """Validate a stored model's coefficients ``{joint: {"form": ..., <name>: number}}``
    (any joints); returns joint → model in the given order.

    A form-less ``yaw``/``pitch`` entry is the seed's two-joint shape: such a model must
    have both (as every model had before arms could have other joints).

    Raises:
        ConfigError: naming ``coefficients[.<joint>[.<name>]]``.

    Example:
        >>> sorted(check_model_coefficients({"elbow": TRUE_F_PITCH.to_dict()}))
        ['elbow']
    """
    if not isinstance(coefficients, dict) or not coefficients:
        raise ConfigError("coefficients: expected a non-empty object {joint: {\"form\": ..., "
                          "<coefficient>: number}}")
    out = {j: check_joint_coefficients(j, c) for j, c in coefficients.items()}
    missing = seed_shape_missing(coefficients)
    if missing is not None:
        raise ConfigError(f"coefficients.{missing}: missing; a model whose yaw/pitch omit "
                          f"'form' (the seed's shape) has both {sorted(JOINT_FORMS)}")
    return out
