"""Identification of the nonlinear terms f(θ, ω) of any arm, joint by joint (seed §III-C).

The seed's procedure, run on a (simulated) arm under a single-joint PD + DOB position
loop at T = 5 ms, recording the DOB's disturbance estimate τ̂_d. Each joint of the arm
(:attr:`ArmParams.joints <encbilat.plant.arm.ArmParams.joints>`) is tested in turn on a
fresh arm while every other joint holds its initial angle θ₀ under the same loop:

1. **static test** — stand still at the joint's range rounded inward to 10°, in 10°
   steps (:func:`static_angles_deg`; the seed's yaw −120…120°, pitch 10…80°;
   :attr:`IdentSettings.static_deg` overrides a joint's angles); the mean τ̂_d at each
   angle gives the static part;
2. **constant-velocity test** — move at ±0.05…0.5 rad/s (0.05 steps) and 0.6…1.0 rad/s
   (0.1 steps) inside the range less a 5° margin; τ̂_d minus the static part gives the
   friction.

The form fitted to a joint is its model family (:func:`joint_form`): the family of the
joint's f̂, or of its physics f when f̂ is None:

- :class:`~encbilat.plant.nonlinear.CableFrictionModel` (``"cable_friction"``, the
  seed's yaw): static ``a_c θ + b_c`` (linear least squares), friction
  ``a_f atan(b_f ω + c_f) + d_f``;
- :class:`~encbilat.plant.nonlinear.GravityFrictionModel` (``"gravity_friction"``, the
  seed's pitch, the three-joint shoulder and elbow): static ``a_g sin(b_g θ + c_g)``,
  friction ``a_f atan(b_f ω + c_f) + d_f ω + e_f``;
- :class:`~encbilat.plant.nonlinear.ZeroModel`: the cable/linear form. A joint that
  declares no f may still have a spring, an offset or friction; the linear form
  measures them (a_c ≈ b_c ≈ 0 is friction only) and its result is a model every
  consumer of f̂ already handles, where a friction-only form would be a new family;
- anything else: :class:`~encbilat.errors.ConfigError` naming the joint, raised before
  any test runs.

Both stages use :func:`scipy.optimize.curve_fit` (:func:`fit_joint` dispatches on the
form). Because τ̂_d is the disturbance through the DOB's low-pass filter, the regressors
θ, ω are passed through the same filter before fitting (removes the lag bias at speed).
With the true torque constant K ≠ K̄ the DOB sees ``(K̄/K)·f``; that is what the
controllers need as f̂ and what the fit recovers. Results are keyed by joint name.

:func:`default_f_hat` returns the committed result for the default simulated arm
(:mod:`encbilat.trial._f_hat_default`); :func:`regenerate_default_f_hat` recomputes it.

Example:
    >>> from encbilat.plant.arm import ArmParams
    >>> from encbilat.plant.presets import THREE_JOINT_ARM
    >>> from encbilat.trial.ident import (IdentSettings, arm_forms, default_f_hat,
    ...                                   identify, static_angles_deg)
    >>> sorted(default_f_hat())
    ['pitch', 'yaw']
    >>> arm_forms(THREE_JOINT_ARM)
    {'yaw': 'cable_friction', 'shoulder': 'gravity_friction', 'elbow': 'gravity_friction'}
    >>> static_angles_deg(THREE_JOINT_ARM.spec("elbow"))
    (20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0, 110.0)
    >>> elbow_only = ArmParams((THREE_JOINT_ARM.spec("elbow"),), name="elbow")
    >>> result = identify(elbow_only, IdentSettings(speeds=(0.2, 0.5, 1.0)))
    >>> type(result.models["elbow"]).__name__, result.residuals["elbow"]["static_rms_nm"] < 1e-3
    ('GravityFrictionModel', True)

``identify(THREE_JOINT_ARM)`` (≈ 3 s) gives ``models`` and ``residuals`` for ``yaw``,
``shoulder`` and ``elbow``; ``encbilat ident --arm three-joint`` does it from the shell.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from encbilat.control.observers import PseudoDerivative, dob_discrete, tustin
from encbilat.control.params import ControllerParams
from encbilat.errors import ConfigError
from encbilat.plant.arm import DEFAULT_ARM, ArmParams, Joint, SimulatedArm
from encbilat.plant.nonlinear import (
    CableFrictionModel,
    FModel,
    GravityFrictionModel,
    ZeroModel,
    check_joint_coefficients,
)
from encbilat.plant.presets import ARMS
from encbilat.record import NodeRecord, TrialRecord
from encbilat.trial.fhat import default_f_hat
from encbilat.trial.result import TrialResult

if TYPE_CHECKING:
    from encbilat.trial.config import TrialConfig

__all__ = [
    "IdentResult",
    "IdentSettings",
    "arm_forms",
    "default_f_hat",
    "fit_cable_friction",
    "fit_from_records",
    "fit_gravity_friction",
    "fit_joint",
    "fit_pitch",
    "fit_yaw",
    "identify",
    "joint_form",
    "models_for_arm",
    "regenerate_default_f_hat",
    "run_ident_trial",
    "run_static_test",
    "run_velocity_test",
    "static_angles_deg",
]

Array = npt.NDArray[np.float64]
FitResult = tuple[FModel, dict[str, float]]

#: f-model family → the form fitted to it (see the module docstring for ZeroModel).
_FAMILY_FORM: tuple[tuple[type, str], ...] = (
    (CableFrictionModel, CableFrictionModel.form),
    (GravityFrictionModel, GravityFrictionModel.form),
    (ZeroModel, CableFrictionModel.form),
)
#: The velocity windows stay this far inside the joint's range.
_VELOCITY_MARGIN = math.radians(5.0)
#: Fewest stand-still angles per joint: the gravity form has three parameters, and a
#: record fit (:func:`fit_from_records`) needs four holds.
_MIN_STATIC = 4


def _speeds() -> tuple[float, ...]:
    return (*(round(0.05 * k, 2) for k in range(1, 11)), 0.6, 0.7, 0.8, 0.9, 1.0)


@dataclass(frozen=True)
class IdentSettings:
    """Settings of the identification experiments (defaults: the seed's, shortened holds).

    Attributes:
        period_s: control period (the seed: 5 ms).
        static_step_deg: stand-still angles are the joint's range rounded inward to this
            step, in this step (:func:`static_angles_deg`).
        static_deg: per-joint stand-still angles (degrees) in place of that grid,
            e.g. ``{"elbow": (30.0, 50.0, 70.0, 90.0)}``; each inside the joint's range.
        speeds: constant-velocity magnitudes in rad/s (each run in both directions).
        settle_s, record_s: per hold / per speed, settling then recording time.
        K_p, K_d: gains of the single-joint PD loop (1/s², 1/s).
        g_d: DOB cut-off of the identification loop (rad/s); lower than the teleoperation
            DOB's 100 rad/s so the stiff friction near ω = 0 does not start a limit cycle
            (which would bias the stand-still means).
        inertia_scale: the identification loop's inertia model is J̄ × this (≈ the arm's
            reflected inertia, e.g. from a step response); with the bare nominal J̄ the
            PD + DOB hold is lightly damped and the stand-still means do not settle.
    """

    period_s: float = 0.005
    static_step_deg: float = 10.0
    static_deg: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    speeds: tuple[float, ...] = field(default_factory=_speeds)
    settle_s: float = 0.5
    record_s: float = 0.5
    K_p: float = 900.0
    K_d: float = 60.0
    g_d: float = 100.0
    inertia_scale: float = 8.0

    def __post_init__(self) -> None:
        for n in ("period_s", "static_step_deg", "settle_s", "record_s", "K_p", "K_d", "g_d",
                  "inertia_scale"):  # fmt: skip
            v = getattr(self, n)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"IdentSettings.{n}: expected > 0, got {v!r}")
        if not self.speeds or any(not (s > 0) for s in self.speeds):
            raise ConfigError(
                f"IdentSettings.speeds: expected positive speeds, got {self.speeds!r}"
            )
        if not isinstance(self.static_deg, Mapping):
            raise ConfigError("IdentSettings.static_deg: expected {joint: (angles in deg)}, "
                              f"got {type(self.static_deg).__name__}")  # fmt: skip
        angles: dict[str, tuple[float, ...]] = {}
        for name, values in self.static_deg.items():
            try:
                a = tuple(float(v) for v in values)
            except (TypeError, ValueError):
                a = ()
            if not a or not all(math.isfinite(v) for v in a):
                raise ConfigError(f"IdentSettings.static_deg[{name!r}]: expected finite "
                                  f"angles in degrees, got {values!r}")  # fmt: skip
            angles[str(name)] = a
        object.__setattr__(self, "static_deg", angles)


def joint_form(joint: Joint) -> str:
    """The form fitted to ``joint``: ``"cable_friction"`` or ``"gravity_friction"``, from
    the family of its f̂ (its physics f when f̂ is None); ZeroModel → ``"cable_friction"``.

    Raises:
        ConfigError: the model is of no known family (the message names the joint).
    """
    model: Any = joint.f_hat if joint.f_hat is not None else joint.physics.f
    for family, form in _FAMILY_FORM:
        if isinstance(model, family):
            return form
    which = "f_hat" if joint.f_hat is not None else "physics.f"
    raise ConfigError(
        f"identification: joint {joint.name!r} has a {which} of unknown family "
        f"{type(model).__name__}; expected one of "
        f"{[family.__name__ for family, _ in _FAMILY_FORM]}"
    )


def arm_forms(arm: ArmParams) -> dict[str, str]:
    """Joint name → :func:`joint_form`, in the arm's joint order (raises like it)."""
    return {j.name: joint_form(j) for j in arm.joints}


def models_for_arm(coefficients: Mapping[str, Any], arm: ArmParams) -> dict[str, FModel]:
    """A stored plant model's f̂ for each joint of ``arm`` (in the arm's order).

    Every joint of the arm needs coefficients of its :func:`joint_form` (a model fitted
    for another family would compensate the wrong physics); joints the arm does not have
    are ignored (a model of the three-joint arm also covers a seed arm's yaw).

    Raises:
        ConfigError: a joint without coefficients or with another form (named), or
            invalid coefficients (see :func:`~encbilat.plant.nonlinear.check_joint_coefficients`).

    Example:
        >>> from encbilat.plant.nonlinear import TRUE_F_PITCH, TRUE_F_YAW
        >>> sorted(models_for_arm({"yaw": TRUE_F_YAW.to_dict(), "pitch": TRUE_F_PITCH.to_dict(),
        ...                        "elbow": TRUE_F_PITCH.to_dict()}, DEFAULT_ARM))
        ['pitch', 'yaw']
    """
    out: dict[str, FModel] = {}
    for j in arm.joints:
        if j.name not in coefficients:
            raise ConfigError(f"plant model: no coefficients for joint {j.name!r} of the arm "
                              f"(its joints: {list(arm.names)}; the model has "
                              f"{sorted(coefficients)}); fit a model on this arm")  # fmt: skip
        model = check_joint_coefficients(j.name, coefficients[j.name])
        want = joint_form(j)
        if model.form != want:
            raise ConfigError(f"plant model: coefficients.{j.name} are of form "
                              f"{model.form!r}, but joint {j.name!r} of the arm takes the "
                              f"{want!r} form")  # fmt: skip
        out[j.name] = model
    return out


def static_angles_deg(joint: Joint, step_deg: float = 10.0) -> tuple[float, ...]:
    """The stand-still angles of the static test: the joint's range rounded inward to
    ``step_deg``, every ``step_deg`` (the seed's yaw: −120…120°, pitch 10…80°).
    """
    lo = math.degrees(joint.physics.theta_min) / step_deg
    hi = math.degrees(joint.physics.theta_max) / step_deg
    # the tolerance keeps a range end that is a multiple of the step after the
    # rad → deg round trip (80° may come back as 79.999…)
    k0, k1 = math.ceil(lo - 1e-9), math.floor(hi + 1e-9)
    return tuple(float(k * step_deg) for k in range(k0, k1 + 1))


def _static_plan_angles(arm: ArmParams, st: IdentSettings) -> dict[str, tuple[float, ...]]:
    """Each joint's stand-still angles (the settings' override or the range grid)."""
    unknown = sorted(set(st.static_deg) - set(arm.names))
    if unknown:
        raise ConfigError(f"IdentSettings.static_deg: joint(s) {unknown} not in the arm "
                          f"(its joints: {list(arm.names)})")  # fmt: skip
    out: dict[str, tuple[float, ...]] = {}
    for j in arm.joints:
        angles = st.static_deg.get(j.name) or static_angles_deg(j, st.static_step_deg)
        lo, hi = math.degrees(j.physics.theta_min), math.degrees(j.physics.theta_max)
        outside = [a for a in angles if not lo - 1e-9 <= a <= hi + 1e-9]
        if outside:
            raise ConfigError(f"identification: joint {j.name!r}: stand-still angle(s) "
                              f"{outside} outside its range [{lo:g}, {hi:g}]°")  # fmt: skip
        if len(angles) < _MIN_STATIC:
            raise ConfigError(
                f"identification: joint {j.name!r} has {len(angles)} stand-still angle(s) "
                f"in [{lo:g}, {hi:g}]°, need ≥ {_MIN_STATIC}; fix: a smaller "
                f"IdentSettings.static_step_deg or IdentSettings.static_deg[{j.name!r}]"
            )
        out[j.name] = angles
    return out


def _check_velocity_range(arm: ArmParams, st: IdentSettings) -> None:
    travel = max(st.speeds) * (st.settle_s + st.record_s)
    for j in arm.joints:
        span = j.physics.theta_max - j.physics.theta_min - 2 * _VELOCITY_MARGIN
        if travel > span:
            raise ConfigError(
                f"IdentSettings: {max(st.speeds)} rad/s for {st.settle_s + st.record_s} s "
                f"exceeds the {j.name} range; fix: shorten settle_s/record_s"
            )


class _Plan:
    """A reference trajectory for one axis: θ, ω, α and a label per sample (-1: ignore)."""

    def __init__(self, T: float, theta0: float) -> None:
        self.T = T
        self.theta: list[float] = []
        self.omega: list[float] = []
        self.alpha: list[float] = []
        self.label: list[int] = []
        self.pos = theta0

    def move(self, target: float, speed: float = 1.0) -> None:
        d = target - self.pos
        dur = max(0.3, 1.6 * abs(d) / speed)
        n = max(1, round(dur / self.T))
        for k in range(1, n + 1):
            u = k / n
            s = 0.5 - 0.5 * math.cos(math.pi * u)
            ds = 0.5 * math.pi * math.sin(math.pi * u) / dur
            dds = 0.5 * math.pi**2 * math.cos(math.pi * u) / dur**2
            self._add(self.pos + d * s, d * ds, d * dds, -1)
        self.pos = target

    def hold(self, seconds: float, label: int = -1) -> None:
        for _ in range(round(seconds / self.T)):
            self._add(self.pos, 0.0, 0.0, label)

    def ramp(self, speed: float, settle_s: float, record_s: float, label: int) -> None:
        T = self.T
        for k in range(round((settle_s + record_s) / T)):
            self.pos += speed * T
            self._add(self.pos, speed, 0.0, label if k * T >= settle_s else -1)

    def _add(self, th: float, w: float, a: float, label: int) -> None:
        self.theta.append(th)
        self.omega.append(w)
        self.alpha.append(a)
        self.label.append(label)


def _run_plan(
    arm: SimulatedArm,
    plans: dict[str, _Plan],
    settings: IdentSettings,
    stop: threading.Event | None = None,
) -> dict[str, dict[str, Array]]:
    """Run every joint's plan under its own PD + DOB loop; returns per joint θ, ω, τ̂_d,
    i, label, t."""
    T = settings.period_s
    n = min(len(p.theta) for p in plans.values())
    names = arm.names
    out: dict[str, dict[str, list[float]]] = {
        ax: {"theta": [], "omega": [], "tau_d": [], "i": [], "label": [], "t": []} for ax in plans
    }
    loops: dict[str, dict[str, Any]] = {}
    for ax in plans:
        nominal = arm.params.spec(ax).controller
        par: ControllerParams = nominal.replace(
            g_d=settings.g_d, J_nom=nominal.J_nom * settings.inertia_scale
        )
        d = dob_discrete(par, T)
        loops[ax] = {
            "pd": PseudoDerivative(par.g_p, T),
            "A": float(d.A[0, 0]), "B1": float(d.B[0, 0]), "B2": float(d.B[0, 1]),
            "C": float(d.C[0, 0]), "D1": float(d.D[0, 0]), "D2": float(d.D[0, 1]),
            "J": par.J_nom, "K": par.K_nom, "q": 0.0, "i": 0.0,
            "imax": arm.limits[ax].current_max, "idx": names.index(ax),
        }  # fmt: skip
    arm.enable()
    Kp, Kd = settings.K_p, settings.K_d
    for k in range(n):
        if stop is not None and k % 64 == 0 and stop.is_set():
            break
        th = arm.read_angles()
        cur = [0.0] * len(names)
        for ax, p in plans.items():
            L = loops[ax]
            idx = L["idx"]
            w = L["pd"].step(th[idx])
            tau_d = L["C"] * L["q"] + L["D1"] * L["i"] + L["D2"] * w
            L["q"] = L["A"] * L["q"] + L["B1"] * L["i"] + L["B2"] * w
            acc = p.alpha[k] + Kp * (p.theta[k] - th[idx]) + Kd * (p.omega[k] - w)
            i = (L["J"] * acc + tau_d) / L["K"]
            i = max(-L["imax"], min(L["imax"], i))
            L["i"] = i
            cur[idx] = i
            o = out[ax]
            o["theta"].append(th[idx])
            o["omega"].append(w)
            o["tau_d"].append(tau_d)
            o["i"].append(i)
            o["label"].append(p.label[k])
            o["t"].append(k * T)
        arm.write_currents(cur)
        arm.advance(T)
    arm.disable()
    return {ax: {k: np.asarray(v, dtype=float) for k, v in o.items()} for ax, o in out.items()}


def _one_joint_plans(
    arm: SimulatedArm, tested: str, build: Callable[[_Plan], None], period_s: float
) -> dict[str, _Plan]:
    """The tested joint's plan (``build`` fills it) and a hold at θ₀ for every other
    joint, held 1 s past the test's end."""
    th0 = arm.true_state()[0]
    idx = arm.names.index(tested)
    p = _Plan(period_s, th0[idx])
    build(p)
    plans = {tested: p}
    for k, name in enumerate(arm.names):
        if name != tested:
            q = _Plan(period_s, th0[k])
            q.hold(len(p.theta) * period_s + 1.0)
            plans[name] = q
    return plans


def _lowpass(x: Array, g: float, T: float) -> Array:
    """The DOB's Tustin low-pass g/(s+g) applied to a sampled signal (zero initial state)."""
    d = tustin(np.array([[-g]]), np.array([[g]]), np.array([[1.0]]), np.array([[0.0]]), T)
    A, B, C, D = float(d.A[0, 0]), float(d.B[0, 0]), float(d.C[0, 0]), float(d.D[0, 0])
    y = np.empty_like(x)
    s = x[0] * B / (1.0 - A)  # start in steady state
    for k, v in enumerate(x):
        y[k] = C * s + D * v
        s = A * s + B * v
    return y


def run_static_test(
    arm_params: ArmParams = DEFAULT_ARM,
    settings: IdentSettings | None = None,
    stop: threading.Event | None = None,
) -> dict[str, dict[str, Array]]:
    """Stand-still test, one joint at a time; per joint the arrays ``theta`` and
    ``tau_d`` (mean per angle) and the raw samples ``raw``.

    Raises:
        ConfigError: a joint of unknown f family, or bad stand-still angles (before any
            joint runs).
    """
    st = settings or IdentSettings()
    arm_forms(arm_params)
    grid = _static_plan_angles(arm_params, st)
    result: dict[str, dict[str, Any]] = {}
    for ax, angles in grid.items():
        arm = SimulatedArm(arm_params)

        def build(p: _Plan, angles: tuple[float, ...] = angles) -> None:
            for m, a in enumerate(angles):
                p.move(math.radians(a), speed=1.0)
                p.hold(st.settle_s)
                p.hold(st.record_s, label=m)

        raw = _run_plan(arm, _one_joint_plans(arm, ax, build, st.period_s), st, stop)[ax]
        th, td = [], []
        for m in range(len(angles)):
            sel = raw["label"] == m
            if sel.any():
                th.append(float(raw["theta"][sel].mean()))
                td.append(float(raw["tau_d"][sel].mean()))
        result[ax] = {"theta": np.array(th), "tau_d": np.array(td), "raw": raw}
    return result


def run_velocity_test(
    arm_params: ArmParams = DEFAULT_ARM,
    settings: IdentSettings | None = None,
    stop: threading.Event | None = None,
) -> dict[str, dict[str, Array]]:
    """Constant-velocity test, one joint at a time; per joint the recorded samples (θ,
    ω, τ̂_d, filtered regressors ``theta_f``, ``omega_f``) inside the constant-velocity
    windows, and ``raw``.

    Raises:
        ConfigError: a joint of unknown f family, or a speed × window that does not fit
            in a joint's range (before any joint runs).
    """
    st = settings or IdentSettings()
    arm_forms(arm_params)
    _check_velocity_range(arm_params, st)
    result: dict[str, dict[str, Any]] = {}
    for joint in arm_params.joints:
        ax = joint.name
        arm = SimulatedArm(arm_params)
        lo = joint.physics.theta_min + _VELOCITY_MARGIN
        hi = joint.physics.theta_max - _VELOCITY_MARGIN

        def build(p: _Plan, lo: float = lo, hi: float = hi) -> None:
            m = 0
            for v in st.speeds:
                for sign in (1.0, -1.0):
                    p.move(lo if sign > 0 else hi, speed=1.5)
                    p.hold(0.2)
                    p.ramp(sign * v, st.settle_s, st.record_s, label=m)
                    p.hold(0.1)
                    m += 1

        raw = _run_plan(arm, _one_joint_plans(arm, ax, build, st.period_s), st, stop)[ax]
        g = st.g_d
        th_f = _lowpass(raw["theta"], g, st.period_s)
        w_f = _lowpass(raw["omega"], g, st.period_s)
        sel = raw["label"] >= 0
        result[ax] = {
            "theta": raw["theta"][sel], "omega": raw["omega"][sel], "tau_d": raw["tau_d"][sel],
            "theta_f": th_f[sel], "omega_f": w_f[sel], "label": raw["label"][sel], "raw": raw,
        }  # fmt: skip
    return result


def _rms(r: Array) -> float:
    return float(np.sqrt(np.mean(np.square(r)))) if r.size else math.nan


def fit_cable_friction(
    static: dict[str, Array], velocity: dict[str, Array]
) -> tuple[CableFrictionModel, dict[str, float]]:
    """Fit the cable/linear form (the seed's yaw) to one joint's test data; returns the
    model and the fit residual RMS (Nm) of both stages.

    Args:
        static: ``theta``, ``tau_d``: the stand-still means.
        velocity: ``tau_d``, ``theta_f``, ``omega_f``: the constant-velocity samples.
    """
    from scipy.optimize import curve_fit

    th, td = static["theta"], static["tau_d"]
    A = np.column_stack([th, np.ones_like(th)])
    (a_c, b_c), *_ = np.linalg.lstsq(A, td, rcond=None)
    res_s = td - (a_c * th + b_c)
    r = velocity["tau_d"] - (a_c * velocity["theta_f"] + b_c)
    w = velocity["omega_f"]

    def fr(w: Array, a_f: float, b_f: float, c_f: float, d_f: float) -> Array:
        return a_f * np.arctan(b_f * w + c_f) + d_f

    p0 = [max(1e-4, float(np.abs(r).max()) / 1.5), 20.0, 0.0, 0.0]
    popt, _ = curve_fit(fr, w, r, p0=p0, maxfev=20000)
    res_v = r - fr(w, *popt)
    model = CableFrictionModel(
        a_c=float(a_c),
        b_c=float(b_c),
        a_f=float(popt[0]),
        b_f=float(popt[1]),
        c_f=float(popt[2]),
        d_f=float(popt[3]),
    )
    if model.a_f < 0:  # atan is odd: (−a, −b, −c) is the same curve
        model = CableFrictionModel(
            model.a_c, model.b_c, -model.a_f, -model.b_f, -model.c_f, model.d_f
        )
    return model, {"static_rms_nm": _rms(res_s), "velocity_rms_nm": _rms(res_v)}


def fit_gravity_friction(
    static: dict[str, Array], velocity: dict[str, Array]
) -> tuple[GravityFrictionModel, dict[str, float]]:
    """Fit the gravity form (the seed's pitch) to one joint's test data; returns the
    model and the fit residual RMS (Nm) of both stages (arguments as
    :func:`fit_cable_friction`'s).

    Raises:
        ConfigError: the static gravity fit did not converge.
    """
    from scipy.optimize import curve_fit

    th, td = static["theta"], static["tau_d"]

    def grav(th: Array, a_g: float, b_g: float, c_g: float) -> Array:
        return a_g * np.sin(b_g * th + c_g)

    best = None
    for c0 in (math.pi / 2, -math.pi / 2):
        try:
            popt, _ = curve_fit(
                grav, th, td, p0=[float(np.abs(td).max()) + 1e-3, 1.0, c0], maxfev=20000
            )
        except RuntimeError:
            continue
        cost = float(np.sum((td - grav(th, *popt)) ** 2))
        if best is None or cost < best[0]:
            best = (cost, popt)
    if best is None:
        raise ConfigError("fit_gravity_friction: the static gravity fit did not converge")
    a_g, b_g, c_g = (float(v) for v in best[1])
    if a_g < 0:  # a sin(x) = (−a) sin(x + π)
        a_g, c_g = -a_g, c_g + math.pi
    c_g = (c_g + math.pi) % (2 * math.pi) - math.pi
    res_s = td - grav(th, a_g, b_g, c_g)
    r = velocity["tau_d"] - grav(velocity["theta_f"], a_g, b_g, c_g)
    w = velocity["omega_f"]

    def fr(w: Array, a_f: float, b_f: float, c_f: float, d_f: float, e_f: float) -> Array:
        return a_f * np.arctan(b_f * w + c_f) + d_f * w + e_f

    p0 = [max(1e-4, float(np.abs(r).max()) / 3.0), 20.0, 0.0, 0.0, 0.0]
    popt, _ = curve_fit(fr, w, r, p0=p0, maxfev=20000)
    res_v = r - fr(w, *popt)
    a_f, b_f, c_f, d_f, e_f = (float(v) for v in popt)
    if a_f < 0:
        a_f, b_f, c_f = -a_f, -b_f, -c_f
    model = GravityFrictionModel(
        a_g=a_g, b_g=b_g, c_g=c_g, a_f=a_f, b_f=b_f, c_f=c_f, d_f=d_f, e_f=e_f
    )
    return model, {"static_rms_nm": _rms(res_s), "velocity_rms_nm": _rms(res_v)}


#: The seed's names of the two fits.
fit_yaw = fit_cable_friction
fit_pitch = fit_gravity_friction


def _cable_static(c: dict[str, float], theta: Array) -> Array:
    return c["a_c"] * theta + c["b_c"]


def _gravity_static(c: dict[str, float], theta: Array) -> Array:
    return c["a_g"] * np.sin(c["b_g"] * theta + c["c_g"])


#: form → (the fit, the static part of its coefficients at θ).
_FORMS: dict[str, tuple[Callable[[dict[str, Array], dict[str, Array]], FitResult],
                        Callable[[dict[str, float], Array], Array]]] = {
    CableFrictionModel.form: (fit_cable_friction, _cable_static),
    GravityFrictionModel.form: (fit_gravity_friction, _gravity_static),
}  # fmt: skip


def fit_joint(form: str, static: dict[str, Array], velocity: dict[str, Array]) -> FitResult:
    """Fit one joint's test data in ``form`` (:func:`joint_form`'s answer): the model
    and the fit residual RMS (Nm) of both stages.

    Raises:
        ConfigError: an unknown form.
    """
    try:
        fit, _ = _FORMS[form]
    except KeyError:
        raise ConfigError(f"fit: unknown form {form!r}; expected one of {sorted(_FORMS)}"
                          ) from None  # fmt: skip
    return fit(static, velocity)


def _record_forms(static: Mapping[str, Any], arm: ArmParams | None) -> dict[str, str]:
    """The joints to fit from records and their forms: the arm's, or (no arm) the
    static record's ``label_<joint>`` columns, each in its preset joint's form."""
    if arm is not None:
        return arm_forms(arm)
    names = [c[len("label_"):] for c in static if c.startswith("label_")]
    if not names:
        raise ConfigError("fit: the static record has no label_<joint> column; "
                          "use an ident-static run")  # fmt: skip
    preset: dict[str, Joint] = {}
    for a in ARMS.values():
        for j in a.joints:
            preset.setdefault(j.name, j)
    unknown = [n for n in names if n not in preset]
    if unknown:
        raise ConfigError(f"fit: joint(s) {unknown} are in no preset arm ({sorted(preset)}); "
                          "fix: pass the arm (fit_from_records(..., arm=...))")  # fmt: skip
    return {n: joint_form(preset[n]) for n in names}


def fit_from_records(
    static: dict[str, Array],
    velocity: dict[str, Array],
    *,
    g_d: float | None = None,
    arm: ArmParams | None = None,
) -> dict[str, Any]:
    """Fit every joint from stored identification records (as ``run_ident_trial`` writes).

    Args:
        static: columns of an ``ident-static`` run: ``t``, ``theta_f_<joint>``,
            ``tau_d_f_<joint>``, ``label_<joint>`` (the hold index, −1 outside the windows).
        velocity: the same columns (plus ``omega_f_<joint>``) of an ``ident-velocity`` run.
        g_d: the identification loop's DOB cut-off (default :class:`IdentSettings`'s).
        arm: the identified arm: its joints are fitted, each in its :func:`joint_form`.
            None: the joints of the static record's ``label_<joint>`` columns, each in
            the form of the preset joint of that name (yaw, pitch, shoulder, elbow).

    Returns:
        ``{"models": {joint: coefficients}, "residuals": {joint: {...}}, "points":
        {joint: {"theta": {"x", "y"}, "omega": {"x", "y"}}}}`` — the measured static
        means (θ, τ̂_d) and the velocity samples (ω, τ̂_d minus the fitted static part).

    Raises:
        ConfigError: a column is missing, a record has no identification window, or a
            joint's form is unknown (named).
    """
    g = IdentSettings().g_d if g_d is None else float(g_d)
    forms = _record_forms(static, arm)
    models: dict[str, Any] = {}
    residuals: dict[str, Any] = {}
    points: dict[str, Any] = {}
    for ax, form in forms.items():
        need_s = ("t", f"theta_f_{ax}", f"tau_d_f_{ax}", f"label_{ax}")
        need_v = (*need_s, f"omega_f_{ax}")
        for name, rec, need in (("static", static, need_s), ("velocity", velocity, need_v)):
            missing = [c for c in need if c not in rec]
            if missing:
                raise ConfigError(f"fit: the {name} record has no column(s) {missing}; "
                                  f"use an ident-{name} run")
        lab_s = np.asarray(static[f"label_{ax}"])
        th_s = np.asarray(static[f"theta_f_{ax}"], float)
        td_s = np.asarray(static[f"tau_d_f_{ax}"], float)
        th_m, td_m = [], []
        for m in np.unique(lab_s[lab_s >= 0]):
            sel = (lab_s == m) & np.isfinite(th_s) & np.isfinite(td_s)
            if sel.any():
                th_m.append(float(th_s[sel].mean()))
                td_m.append(float(td_s[sel].mean()))
        if len(th_m) < _MIN_STATIC:
            raise ConfigError(f"fit: the static record has {len(th_m)} {ax} holds; "
                              f"need ≥ {_MIN_STATIC}")  # fmt: skip
        t_v = np.asarray(velocity["t"], float)
        T = float(np.median(np.diff(t_v))) if t_v.size > 1 else 0.0
        if not T > 0:
            raise ConfigError("fit: the velocity record has no time steps")
        ok = np.isfinite(np.asarray(velocity[f"theta_f_{ax}"], float))
        th_v = np.asarray(velocity[f"theta_f_{ax}"], float)[ok]
        w_v = np.asarray(velocity[f"omega_f_{ax}"], float)[ok]
        td_v = np.asarray(velocity[f"tau_d_f_{ax}"], float)[ok]
        lab_v = np.asarray(velocity[f"label_{ax}"])[ok]
        sel = lab_v >= 0
        if sel.sum() < 10:
            raise ConfigError(f"fit: the velocity record has no {ax} constant-speed window")
        vel = {"theta": th_v[sel], "omega": w_v[sel], "tau_d": td_v[sel],
               "theta_f": _lowpass(th_v, g, T)[sel], "omega_f": _lowpass(w_v, g, T)[sel]}
        st = {"theta": np.array(th_m), "tau_d": np.array(td_m)}
        model, res = fit_joint(form, st, vel)
        c = model.coefficients()
        models[ax] = c
        residuals[ax] = res
        static_part = _FORMS[form][1](c, vel["theta_f"])
        step = max(1, int(sel.sum()) // 400)  # enough points to see the fit
        points[ax] = {
            "theta": {"x": st["theta"].tolist(), "y": st["tau_d"].tolist()},
            "omega": {"x": vel["omega_f"][::step].tolist(),
                      "y": (vel["tau_d"] - static_part)[::step].tolist()},
        }
    return {"models": models, "residuals": residuals, "points": points}


@dataclass
class IdentResult:
    """Identified models, fit residuals and the test data, keyed by joint name."""

    models: dict[str, FModel]
    residuals: dict[str, dict[str, float]]
    static: dict[str, dict[str, Array]]
    velocity: dict[str, dict[str, Array]]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able coefficients and residuals."""
        return {
            "models": {ax: m.to_dict() for ax, m in self.models.items()},
            "residuals": self.residuals,
        }


def _fit_all(
    forms: dict[str, str], static: dict[str, dict[str, Array]],
    velocity: dict[str, dict[str, Array]],
) -> tuple[dict[str, FModel], dict[str, dict[str, float]]]:
    models: dict[str, FModel] = {}
    residuals: dict[str, dict[str, float]] = {}
    for ax, form in forms.items():
        models[ax], residuals[ax] = fit_joint(form, static[ax], velocity[ax])
    return models, residuals


def identify(
    arm_params: ArmParams = DEFAULT_ARM,
    settings: IdentSettings | None = None,
    *,
    progress: Callable[[float], None] | None = None,
    stop: threading.Event | None = None,
) -> IdentResult:
    """Run both tests on every joint of the arm and fit each joint's form.

    Raises:
        ConfigError: a joint whose f model is of no known family (named), or settings
            that do not fit a joint's range — before any test runs.
    """
    st = settings or IdentSettings()
    forms = arm_forms(arm_params)
    _static_plan_angles(arm_params, st)
    _check_velocity_range(arm_params, st)
    static = run_static_test(arm_params, st, stop)
    if progress is not None:
        progress(0.3)
    velocity = run_velocity_test(arm_params, st, stop)
    if progress is not None:
        progress(0.9)
    models, residuals = _fit_all(forms, static, velocity)
    if progress is not None:
        progress(1.0)
    return IdentResult(models, residuals, static, velocity)


_MODULE = Path(__file__).with_name("_f_hat_default.py")


def regenerate_default_f_hat(path: str | Path | None = None) -> IdentResult:
    """Identify the default arm and write the committed module (default its own path)."""
    res = identify()
    target = Path(path) if path is not None else _MODULE
    models = {ax: m.to_dict() for ax, m in res.models.items()}
    text = (
        '"""Generated by encbilat.trial.ident.regenerate_default_f_hat(); do not edit.\n\n'
        'f̂ identified on the default simulated arm (seed §III-C procedure).\n"""\n\n'
        f"F_HAT = {json.dumps(models, indent=4)}\n"
        f"RESIDUALS = {json.dumps(res.residuals, indent=4)}\n"
    )
    target.write_text(text)
    return res


def run_ident_trial(
    config: TrialConfig,
    *,
    progress: Callable[[float], None] | None = None,
    stop: threading.Event | None = None,
    arm: ArmParams = DEFAULT_ARM,
) -> TrialResult:
    """``ident-static`` / ``ident-velocity`` scenarios as trials: the identification arm's
    samples become the follower side of the record (``<field>_<joint>`` columns for
    every joint of ``arm``; leader columns stay NaN), the fitted coefficients and
    residuals per joint the metrics.

    Raises:
        ConfigError: a joint of ``arm`` whose f model is of no known family (named),
            before anything runs.
    """
    sc = config.resolved_scenario()
    st = IdentSettings(period_s=config.period_s if config.period_s <= 0.01 else 0.005)
    forms = arm_forms(arm)
    _static_plan_angles(arm, st)
    _check_velocity_range(arm, st)
    static = run_static_test(arm, st, stop)
    if progress is not None:
        progress(0.4)
    velocity = run_velocity_test(arm, st, stop)
    models, residuals = _fit_all(forms, static, velocity)
    src = static if sc.kind == "ident-static" else velocity
    raws: dict[str, Any] = {ax: src[ax]["raw"] for ax in arm.names}
    # each joint was tested on its own run; the record is cut to the shortest
    n = min(len(r["t"]) for r in raws.values())
    first = raws[arm.names[0]]
    data: dict[str, Any] = {"step": np.arange(n), "t": first["t"][:n]}
    for key in ("theta", "omega", "i", "tau_d"):
        for ax in arm.names:
            data[f"{key}_{ax}"] = raws[ax][key][:n]
    follower = NodeRecord("follower", data, joints=arm.names)
    leader = NodeRecord("leader", {"step": np.arange(n), "t": data["t"]}, joints=arm.names)
    record = TrialRecord.from_nodes(
        leader, follower, {f"label_{ax}": raws[ax]["label"][:n] for ax in arm.names},
        {"scenario": sc.to_dict(), "config": config.to_dict()},
        block_axis=arm.names[0], joints=arm.names,
    )  # fmt: skip
    if progress is not None:
        progress(1.0)
    metrics = {
        "models": {ax: m.to_dict() for ax, m in models.items()},
        "residuals": residuals,
        "steps": n,
        "deadline_misses": 0,
    }
    events = [
        {"step": 0, "t": 0.0, "event": "start", "scenario": sc.name},
        {"step": n, "t": n * st.period_s, "event": "end"},
    ]
    return TrialResult(record, metrics, events, config, {"leader": leader, "follower": follower})
