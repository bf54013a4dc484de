"""Identification of the nonlinear terms f(θ, ω) on an arm (seed §III-C).

The seed's procedure, run on a (simulated) arm under a single-arm PD + DOB position
loop at T = 5 ms, recording the DOB's disturbance estimate τ̂_d:

1. **static test** — stand still at yaw −120…120°, pitch 10…80° in 10° steps; the mean
   τ̂_d at each angle gives the cable-spring / gravity part
   (yaw: ``a_c θ + b_c``; pitch: ``a_g sin(b_g θ + c_g)``);
2. **constant-velocity test** — move at ±0.05…0.5 rad/s (0.05 steps) and 0.6…1.0 rad/s
   (0.1 steps); τ̂_d minus the static part gives the friction
   (yaw: ``a_f atan(b_f ω + c_f) + d_f``; pitch: ``… + d_f ω + e_f``).

Both fits use :func:`scipy.optimize.curve_fit`. Because τ̂_d is the disturbance through
the DOB's low-pass filter, the regressors θ, ω are passed through the same filter before
fitting (removes the lag bias at speed). With the true torque constant K ≠ K̄ the DOB
sees ``(K̄/K)·f``; that is what the controllers need as f̂ and what the fit recovers.

:func:`default_f_hat` returns the committed result for the default simulated arm
(:mod:`encbilat.trial._f_hat_default`); :func:`regenerate_default_f_hat` recomputes it.

Example:
    >>> from encbilat.trial.ident import default_f_hat
    >>> sorted(default_f_hat())
    ['pitch', 'yaw']
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from encbilat.control.observers import PseudoDerivative, dob_discrete, tustin
from encbilat.control.params import SEED_PITCH, SEED_YAW, ControllerParams
from encbilat.errors import ConfigError
from encbilat.plant.arm import DEFAULT_ARM, ArmParams, SimulatedArm
from encbilat.plant.nonlinear import (
    CableFrictionModel,
    FModel,
    GravityFrictionModel,
)
from encbilat.record import NodeRecord, TrialRecord
from encbilat.trial.fhat import default_f_hat
from encbilat.trial.result import TrialResult

if TYPE_CHECKING:
    from encbilat.trial.config import TrialConfig

__all__ = [
    "IdentResult",
    "IdentSettings",
    "default_f_hat",
    "fit_from_records",
    "fit_pitch",
    "fit_yaw",
    "identify",
    "regenerate_default_f_hat",
    "run_ident_trial",
    "run_static_test",
    "run_velocity_test",
]

Array = npt.NDArray[np.float64]
_AX = {"yaw": 0, "pitch": 1}
_NOMINAL = {"yaw": SEED_YAW, "pitch": SEED_PITCH}


def _speeds() -> tuple[float, ...]:
    return (*(round(0.05 * k, 2) for k in range(1, 11)), 0.6, 0.7, 0.8, 0.9, 1.0)


@dataclass(frozen=True)
class IdentSettings:
    """Settings of the identification experiments (defaults: the seed's, shortened holds).

    Attributes:
        period_s: control period (the seed: 5 ms).
        static_yaw_deg, static_pitch_deg: stand-still angles.
        speeds: constant-velocity magnitudes in rad/s (each run in both directions).
        settle_s, record_s: per hold / per speed, settling then recording time.
        K_p, K_d: gains of the single-arm PD loop (1/s², 1/s).
        g_d: DOB cut-off of the identification loop (rad/s); lower than the teleoperation
            DOB's 100 rad/s so the stiff friction near ω = 0 does not start a limit cycle
            (which would bias the stand-still means).
        inertia_scale: the identification loop's inertia model is J̄ × this (≈ the arm's
            reflected inertia, e.g. from a step response); with the bare nominal J̄ the
            PD + DOB hold is lightly damped and the stand-still means do not settle.
    """

    period_s: float = 0.005
    static_yaw_deg: tuple[float, ...] = tuple(float(a) for a in range(-120, 121, 10))
    static_pitch_deg: tuple[float, ...] = tuple(float(a) for a in range(10, 81, 10))
    speeds: tuple[float, ...] = field(default_factory=_speeds)
    settle_s: float = 0.5
    record_s: float = 0.5
    K_p: float = 900.0
    K_d: float = 60.0
    g_d: float = 100.0
    inertia_scale: float = 8.0

    def __post_init__(self) -> None:
        for n in ("period_s", "settle_s", "record_s", "K_p", "K_d", "g_d", "inertia_scale"):
            v = getattr(self, n)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"IdentSettings.{n}: expected > 0, got {v!r}")
        if not self.speeds or any(not (s > 0) for s in self.speeds):
            raise ConfigError(
                f"IdentSettings.speeds: expected positive speeds, got {self.speeds!r}"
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
    """Run both axes' plans under PD + DOB; returns per axis θ, ω, τ̂_d, i, label, t."""
    T = settings.period_s
    n = min(len(p.theta) for p in plans.values())
    out: dict[str, dict[str, list[float]]] = {
        ax: {"theta": [], "omega": [], "tau_d": [], "i": [], "label": [], "t": []} for ax in plans
    }
    loops: dict[str, dict[str, Any]] = {}
    for ax, _p in plans.items():
        par: ControllerParams = _NOMINAL[ax].replace(
            g_d=settings.g_d, J_nom=_NOMINAL[ax].J_nom * settings.inertia_scale
        )
        d = dob_discrete(par, T)
        loops[ax] = {
            "pd": PseudoDerivative(par.g_p, T),
            "A": float(d.A[0, 0]), "B1": float(d.B[0, 0]), "B2": float(d.B[0, 1]),
            "C": float(d.C[0, 0]), "D1": float(d.D[0, 0]), "D2": float(d.D[0, 1]),
            "J": par.J_nom, "K": par.K_nom, "q": 0.0, "i": 0.0,
            "imax": arm.limits[ax].current_max,
        }  # fmt: skip
    arm.enable()
    Kp, Kd = settings.K_p, settings.K_d
    for k in range(n):
        if stop is not None and k % 64 == 0 and stop.is_set():
            break
        th = arm.read_angles()
        cur = [0.0, 0.0]
        for ax, p in plans.items():
            L = loops[ax]
            idx = _AX[ax]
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
        arm.write_currents(cur[0], cur[1])
        arm.advance(T)
    arm.disable()
    return {ax: {k: np.asarray(v, dtype=float) for k, v in o.items()} for ax, o in out.items()}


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
    """Stand-still test; per axis the arrays ``theta`` and ``tau_d`` (mean per angle) and
    the raw samples ``raw``.
    """
    st = settings or IdentSettings()
    result: dict[str, dict[str, Any]] = {}
    for ax, angles in (("yaw", st.static_yaw_deg), ("pitch", st.static_pitch_deg)):
        other = "pitch" if ax == "yaw" else "yaw"
        arm = SimulatedArm(arm_params)
        th0 = arm.true_state()[0]
        p = _Plan(st.period_s, th0[_AX[ax]])
        q = _Plan(st.period_s, th0[_AX[other]])
        for m, a in enumerate(angles):
            p.move(math.radians(a), speed=1.0)
            p.hold(st.settle_s)
            p.hold(st.record_s, label=m)
        q.hold(len(p.theta) * st.period_s + 1.0)
        raw = _run_plan(arm, {ax: p, other: q}, st, stop)[ax]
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
    """Constant-velocity test; per axis the recorded samples (θ, ω, τ̂_d filtered regressors
    ``theta_f``, ``omega_f``) inside the constant-velocity windows, and ``raw``.
    """
    st = settings or IdentSettings()
    result: dict[str, dict[str, Any]] = {}
    for ax in ("yaw", "pitch"):
        other = "pitch" if ax == "yaw" else "yaw"
        arm = SimulatedArm(arm_params)
        lim = arm.limits[ax]
        margin = math.radians(5.0)
        lo, hi = lim.theta_min + margin, lim.theta_max - margin
        th0 = arm.true_state()[0]
        p = _Plan(st.period_s, th0[_AX[ax]])
        q = _Plan(st.period_s, th0[_AX[other]])
        m = 0
        for v in st.speeds:
            for sign in (1.0, -1.0):
                travel = v * (st.settle_s + st.record_s)
                if travel > hi - lo:
                    raise ConfigError(
                        f"IdentSettings: {v} rad/s for {st.settle_s + st.record_s} s exceeds the "
                        f"{ax} range; fix: shorten settle_s/record_s"
                    )
                start = lo if sign > 0 else hi
                p.move(start, speed=1.5)
                p.hold(0.2)
                p.ramp(sign * v, st.settle_s, st.record_s, label=m)
                p.hold(0.1)
                m += 1
        q.hold(len(p.theta) * st.period_s + 1.0)
        raw = _run_plan(arm, {ax: p, other: q}, st, stop)[ax]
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


def fit_yaw(
    static: dict[str, Array], velocity: dict[str, Array]
) -> tuple[CableFrictionModel, dict[str, float]]:
    """Fit the yaw form; returns the model and fit residual RMS (Nm) of both stages."""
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


def fit_pitch(
    static: dict[str, Array], velocity: dict[str, Array]
) -> tuple[GravityFrictionModel, dict[str, float]]:
    """Fit the pitch form; returns the model and fit residual RMS (Nm) of both stages."""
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
        raise ConfigError("fit_pitch: the static gravity fit did not converge")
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


def fit_from_records(
    static: dict[str, Array], velocity: dict[str, Array], *, g_d: float | None = None
) -> dict[str, Any]:
    """Fit both joints from stored identification records (as ``run_ident_trial`` writes).

    Args:
        static: columns of an ``ident-static`` run: ``t``, ``theta_f_{ax}``,
            ``tau_d_f_{ax}``, ``label_{ax}`` (the hold index, −1 outside the windows).
        velocity: the same columns (plus ``omega_f_{ax}``) of an ``ident-velocity`` run.
        g_d: the identification loop's DOB cut-off (default :class:`IdentSettings`'s).

    Returns:
        ``{"models": {ax: coefficients}, "residuals": {ax: {...}}, "points": {ax:
        {"theta": {"x", "y"}, "omega": {"x", "y"}}}}`` — the measured static means
        (θ, τ̂_d) and the velocity samples (ω, τ̂_d minus the fitted static part).

    Raises:
        ConfigError: a column is missing or a record has no identification window.
    """
    g = IdentSettings().g_d if g_d is None else float(g_d)
    models: dict[str, Any] = {}
    residuals: dict[str, Any] = {}
    points: dict[str, Any] = {}
    for ax in ("yaw", "pitch"):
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
        if len(th_m) < 4:
            raise ConfigError(f"fit: the static record has {len(th_m)} {ax} holds; need ≥ 4")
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
        model, res = (fit_yaw if ax == "yaw" else fit_pitch)(st, vel)  # type: ignore[operator]
        c = model.coefficients()
        models[ax] = c
        residuals[ax] = res
        static_part = (c["a_c"] * vel["theta_f"] + c["b_c"] if ax == "yaw" else
                       c["a_g"] * np.sin(c["b_g"] * vel["theta_f"] + c["c_g"]))
        step = max(1, int(sel.sum()) // 400)  # enough points to see the fit
        points[ax] = {
            "theta": {"x": st["theta"].tolist(), "y": st["tau_d"].tolist()},
            "omega": {"x": vel["omega_f"][::step].tolist(),
                      "y": (vel["tau_d"] - static_part)[::step].tolist()},
        }
    return {"models": models, "residuals": residuals, "points": points}


@dataclass
class IdentResult:
    """Identified models, fit residuals and the test data."""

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


def identify(
    arm_params: ArmParams = DEFAULT_ARM,
    settings: IdentSettings | None = None,
    *,
    progress: Callable[[float], None] | None = None,
    stop: threading.Event | None = None,
) -> IdentResult:
    """Run both tests on the arm and fit both forms."""
    st = settings or IdentSettings()
    static = run_static_test(arm_params, st, stop)
    if progress is not None:
        progress(0.3)
    velocity = run_velocity_test(arm_params, st, stop)
    if progress is not None:
        progress(0.9)
    my, ry = fit_yaw(static["yaw"], velocity["yaw"])
    mp, rp = fit_pitch(static["pitch"], velocity["pitch"])
    if progress is not None:
        progress(1.0)
    return IdentResult({"yaw": my, "pitch": mp}, {"yaw": ry, "pitch": rp}, static, velocity)


_MODULE = Path(__file__).with_name("_f_hat_default.py")
def regenerate_default_f_hat(path: str | Path | None = None) -> IdentResult:
    """Identify the default arm and write the committed module (default its own path)."""
    res = identify()
    target = Path(path) if path is not None else _MODULE
    import json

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
    samples become the follower side of the record (leader columns stay NaN), the fitted
    coefficients and residuals the metrics.
    """

    sc = config.resolved_scenario()
    st = IdentSettings(period_s=config.period_s if config.period_s <= 0.01 else 0.005)
    static = run_static_test(arm, st, stop)
    if progress is not None:
        progress(0.4)
    velocity = run_velocity_test(arm, st, stop)
    my, ry = fit_yaw(static["yaw"], velocity["yaw"])
    mp, rp = fit_pitch(static["pitch"], velocity["pitch"])
    src = static if sc.kind == "ident-static" else velocity
    ry_raw: Any = src["yaw"]["raw"]
    rp_raw: Any = src["pitch"]["raw"]
    n = min(len(ry_raw["t"]), len(rp_raw["t"]))
    data = {
        "step": np.arange(n), "t": ry_raw["t"][:n],
        "theta_yaw": ry_raw["theta"][:n], "theta_pitch": rp_raw["theta"][:n],
        "omega_yaw": ry_raw["omega"][:n], "omega_pitch": rp_raw["omega"][:n],
        "i_yaw": ry_raw["i"][:n], "i_pitch": rp_raw["i"][:n],
        "tau_d_yaw": ry_raw["tau_d"][:n], "tau_d_pitch": rp_raw["tau_d"][:n],
    }  # fmt: skip
    follower = NodeRecord("follower", data)
    leader = NodeRecord("leader", {"step": np.arange(n), "t": data["t"]})
    record = TrialRecord.from_nodes(
        leader, follower, {"label_yaw": ry_raw["label"][:n], "label_pitch": rp_raw["label"][:n]},
        {"scenario": sc.to_dict(), "config": config.to_dict()},
    )  # fmt: skip
    if progress is not None:
        progress(1.0)
    metrics = {
        "models": {"yaw": my.to_dict(), "pitch": mp.to_dict()},
        "residuals": {"yaw": ry, "pitch": rp},
        "steps": n,
        "deadline_misses": 0,
    }
    events = [
        {"step": 0, "t": 0.0, "event": "start", "scenario": sc.name},
        {"step": n, "t": n * st.period_s, "event": "end"},
    ]
    return TrialResult(record, metrics, events, config, {"leader": leader, "follower": follower})
