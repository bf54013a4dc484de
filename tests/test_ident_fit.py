"""Identification on the simulated arm recovers its f(θ, ω)."""

import json

import numpy as np
import pytest

from encbilat.plant import DEFAULT_ARM, TRUE_F_PITCH, TRUE_F_YAW
from encbilat.trial import TrialConfig, run_trial
from encbilat.trial.fhat import load_f_models, resolve_f_models, save_f_models
from encbilat.trial.ident import default_f_hat, identify, regenerate_default_f_hat

_SCALE = {
    "yaw": 0.5 / DEFAULT_ARM.yaw.torque_constant,
    "pitch": 0.5106 / DEFAULT_ARM.pitch.torque_constant,
}
_AMPL = {"a_c", "b_c", "a_f", "d_f", "a_g", "e_f"}


@pytest.fixture(scope="module")
def ident():
    return identify()


def _seen(true, ax):
    """The truth as the DOB sees it: amplitudes scaled by K̄/K."""
    c = true.coefficients()
    return {k: v * _SCALE[ax] if k in _AMPL else v for k, v in c.items()}


@pytest.mark.parametrize(
    "ax, true, tight",
    [
        ("yaw", TRUE_F_YAW, ("a_c", "a_f", "b_f")),
        ("pitch", TRUE_F_PITCH, ("a_g", "b_g", "a_f", "d_f")),
    ],
)
def test_recovers_coefficients(ident, ax, true, tight):
    got = ident.models[ax].coefficients()
    exp = _seen(true, ax)
    for k in tight:
        assert got[k] == pytest.approx(exp[k], rel=0.10), k
    assert abs(got["c_f"]) < 0.6
    # the fitted function matches the truth over the operating range within a few %
    lim = DEFAULT_ARM.limits[ax]
    th = np.linspace(lim.theta_min, lim.theta_max, 25)
    for w in (-1.0, -0.3, -0.05, 0.05, 0.3, 1.0):
        f_fit = ident.models[ax].evaluate(th, w)
        f_true = true.evaluate(th, w) * _SCALE[ax]
        span = np.ptp(true.evaluate(th, np.full_like(th, w))) + 0.02
        assert np.max(np.abs(f_fit - f_true)) < 0.05 * span + 1e-3
    for r in ident.residuals[ax].values():
        assert r < 2e-3


def test_yaw_constant_term_recovered(ident):
    m = ident.models["yaw"]
    assert m.b_c + m.d_f == pytest.approx(TRUE_F_YAW.b_c * _SCALE["yaw"], rel=0.03)
    assert m.a_c == pytest.approx(TRUE_F_YAW.a_c * _SCALE["yaw"], rel=0.03)


def test_committed_default_matches_regeneration(tmp_path):
    target = tmp_path / "f_hat.py"
    res = regenerate_default_f_hat(target)
    ns: dict = {}
    exec(target.read_text(), ns)
    committed = default_f_hat()
    # What must match is the function f̂(θ, ω) the controllers compensate. numpy's arctan
    # differs in the last bits between CPUs (SVML kernels on AVX-512; libm's atan without
    # it), and the friction fit has one near-degenerate direction (c_f, the offset inside
    # atan, against d_f): on a CPU without AVX-512 the committed file's c_f ≈ 9e-5 comes
    # out 2.6e-7 higher, and f̂ moves by < 4e-9 Nm. So: the function within 1e-7 Nm over
    # the operating range, and every coefficient within 1e-6 relative or 1e-6 absolute.
    for ax in ("yaw", "pitch"):
        got = ns["F_HAT"][ax]
        want = committed[ax].to_dict()
        assert got["form"] == want["form"]
        for k, v in want.items():
            if k != "form":
                assert got[k] == pytest.approx(v, rel=1e-6, abs=1e-6), (ax, k)
        assert res.models[ax].to_dict()["form"] == want["form"]
        lim = DEFAULT_ARM.limits[ax]
        th = np.linspace(lim.theta_min, lim.theta_max, 49)
        for w in np.linspace(-2.0, 2.0, 81):
            diff = res.models[ax].evaluate(th, w) - committed[ax].evaluate(th, w)
            assert np.max(np.abs(diff)) < 1e-7, (ax, w)


def test_identified_f_hat_is_the_trial_default(tmp_path):
    assert TrialConfig().f_model == "identified"
    assert resolve_f_models("identified") == default_f_hat()
    p = tmp_path / "f.json"
    save_f_models(default_f_hat(), p)
    assert load_f_models(p) == default_f_hat()
    json.loads(p.read_text())
    res = run_trial(TrialConfig(duration_s=1.0, f_model=str(p)))
    assert res.metrics["steps"] == 50


def test_ident_scenario_as_trial():
    res = run_trial(TrialConfig(scenario="ident-static", period_s=0.005))
    assert set(res.metrics["models"]) == {"yaw", "pitch"}
    assert len(res.record) > 100
    json.dumps(res.metrics)
