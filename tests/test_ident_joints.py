"""Identification over any arm's joints: the three-joint preset (yaw, shoulder pitch and
elbow pitch with gravity) recovers each joint's true f, each joint is fitted in its
f-model family, records and results are keyed by joint, and a joint of an unknown
family is refused (named) before anything runs."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from encbilat.control.params import ControllerParams
from encbilat.errors import ConfigError
from encbilat.plant.arm import DEFAULT_ARM, ArmParams, Joint, JointPhysics, SimulatedArm
from encbilat.plant.nonlinear import ZERO_F, CableFrictionModel, GravityFrictionModel
from encbilat.plant.presets import ELBOW_JOINT, THREE_JOINT_ARM
from encbilat.trial import TrialConfig, ident_cli, run_trial
from encbilat.trial.fhat import load_f_models
from encbilat.trial.ident import (
    IdentResult,
    IdentSettings,
    _one_joint_plans,
    arm_forms,
    fit_from_records,
    fit_joint,
    identify,
    joint_form,
    run_ident_trial,
    run_static_test,
    run_velocity_test,
    static_angles_deg,
)

THREE = THREE_JOINT_ARM.names  # ('yaw', 'shoulder', 'elbow')


@pytest.fixture(scope="module")
def three() -> IdentResult:
    return identify(THREE_JOINT_ARM)


@pytest.fixture(scope="module")
def seed() -> IdentResult:
    return identify(DEFAULT_ARM)


def _scale(joint: Joint) -> float:
    """The DOB sees (K̄/K)·f: that is what the fit recovers."""
    return joint.controller.K_nom / joint.physics.torque_constant


# -- the three-joint arm recovers every joint's f --------------------------------------


def test_three_joint_forms_follow_the_joint_families(three: IdentResult) -> None:
    assert arm_forms(THREE_JOINT_ARM) == {"yaw": "cable_friction",
                                          "shoulder": "gravity_friction",
                                          "elbow": "gravity_friction"}
    assert tuple(three.models) == THREE and tuple(three.residuals) == THREE
    assert isinstance(three.models["yaw"], CableFrictionModel)
    assert isinstance(three.models["shoulder"], GravityFrictionModel)
    assert isinstance(three.models["elbow"], GravityFrictionModel)
    json.dumps(three.to_dict())


@pytest.mark.parametrize("name", THREE)
def test_three_joint_fit_matches_the_true_f(three: IdentResult, name: str) -> None:
    # The seed arm's test (test_ident_fit) accepts, on each speed line, a max error of
    # 5 % of the true f's span over the range (+ 0.02 Nm) + 1e-3 Nm; the same bound per
    # joint here, and the RMS over the whole (θ, ω) grid below the tightest line's bound.
    joint = THREE_JOINT_ARM.spec(name)
    model, true, k = three.models[name], joint.physics.f, _scale(joint)
    th = np.linspace(joint.physics.theta_min, joint.physics.theta_max, 25)
    bounds, errors = [], []
    for w in (-1.0, -0.3, -0.05, 0.05, 0.3, 1.0):
        err = model.evaluate(th, w) - true.evaluate(th, w) * k
        bound = 0.05 * (np.ptp(true.evaluate(th, np.full_like(th, w))) + 0.02) + 1e-3
        assert np.max(np.abs(err)) < bound, (name, w, float(np.max(np.abs(err))), bound)
        bounds.append(bound)
    T, W = np.meshgrid(th, np.concatenate([-np.linspace(1.0, 0.05, 20),
                                           np.linspace(0.05, 1.0, 20)]))
    errors = model.evaluate(T, W) - true.evaluate(T, W) * k
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert rms < min(bounds), (name, rms, min(bounds))
    assert rms < 1e-3  # Nm; measured ≈ 7e-5 (yaw), 4e-4 (shoulder), 5e-4 (elbow)
    for r in three.residuals[name].values():
        assert 0 <= r < 2e-3


def test_elbow_gravity_coefficients(three: IdentResult) -> None:
    m, true, k = three.models["elbow"], ELBOW_JOINT.physics.f, _scale(ELBOW_JOINT)
    assert isinstance(true, GravityFrictionModel)
    assert m.a_g == pytest.approx(true.a_g * k, rel=0.10)
    assert m.b_g == pytest.approx(true.b_g, rel=0.10)
    assert m.a_f == pytest.approx(true.a_f * k, rel=0.10)
    assert m.d_f == pytest.approx(true.d_f * k, rel=0.10)


def test_a_joint_does_not_depend_on_the_others(three: IdentResult, seed: IdentResult) -> None:
    # the shoulder is the seed's pitch joint renamed, and the joints are independent
    # axes, each tested while the others hold θ₀: the same numbers
    assert three.models["shoulder"].coefficients() == seed.models["pitch"].coefficients()
    assert three.models["yaw"] == seed.models["yaw"]
    assert three.residuals["shoulder"] == seed.residuals["pitch"]


def test_stand_still_grid_is_the_range_rounded_inward() -> None:
    assert static_angles_deg(DEFAULT_ARM.spec("yaw")) == tuple(
        float(a) for a in range(-120, 121, 10))
    assert static_angles_deg(DEFAULT_ARM.spec("pitch")) == tuple(
        float(a) for a in range(10, 81, 10))
    assert static_angles_deg(ELBOW_JOINT) == tuple(float(a) for a in range(20, 111, 10))
    wrist = _joint("wrist", ZERO_F, theta=(-1.0, 1.0))  # ±57.3°
    assert static_angles_deg(wrist) == tuple(float(a) for a in range(-50, 51, 10))
    assert static_angles_deg(wrist, 25.0) == (-50.0, -25.0, 0.0, 25.0, 50.0)


def test_the_other_joints_hold_their_initial_angle() -> None:
    arm = SimulatedArm(THREE_JOINT_ARM)

    def build(p: Any) -> None:
        p.move(math.radians(90.0))
        p.hold(0.5, label=0)

    plans = _one_joint_plans(arm, "elbow", build, 0.005)
    assert tuple(plans) == ("elbow", "yaw", "shoulder")
    n = len(plans["elbow"].theta)
    for name in ("yaw", "shoulder"):
        q = plans[name]
        assert len(q.theta) >= n  # held past the tested joint's end
        assert set(q.theta) == {THREE_JOINT_ARM.joint(name).theta0}
        assert set(q.omega) == {0.0} and set(q.label) == {-1}


def test_stand_still_override_is_used(three: IdentResult) -> None:
    st = IdentSettings(static_deg={"yaw": (-30.0, -10.0, 10.0, 30.0),
                                   "shoulder": (20.0, 40.0, 60.0, 80.0),
                                   "elbow": (30.0, 50.0, 70.0, 90.0)},
                       settle_s=0.3, record_s=0.2)
    res = run_static_test(THREE_JOINT_ARM, st)
    for name, want in st.static_deg.items():
        assert np.degrees(res[name]["theta"]) == pytest.approx(want, abs=0.3), name
    # the full test's elbow means sit on its 20…110° grid
    assert np.degrees(three.static["elbow"]["theta"]) == pytest.approx(
        static_angles_deg(ELBOW_JOINT), abs=0.3)


# -- ZeroModel joints: the linear (cable) form ------------------------------------------


def _joint(name: str, f: Any, f_hat: Any = None, theta: tuple[float, float] = (-1.0, 1.0)
           ) -> Joint:
    return Joint(name, JointPhysics(inertia=2e-4, torque_constant=0.3, f=f, current_max=2.0,
                                    theta_min=theta[0], theta_max=theta[1]),
                 ControllerParams(J_nom=2e-5, K_nom=0.3, K_p=120.0, K_d=80.0), f_hat=f_hat)


def test_a_zero_f_hat_joint_gets_the_linear_form_and_its_friction() -> None:
    friction = CableFrictionModel(a_f=0.004, b_f=50.0)
    wrist = _joint("wrist", friction, f_hat=ZERO_F)
    assert joint_form(wrist) == "cable_friction"
    assert joint_form(_joint("w", ZERO_F)) == "cable_friction"  # no f̂, physics f ≡ 0
    arm = ArmParams((wrist,), name="wrist-only")
    res = identify(arm, IdentSettings(speeds=(0.05, 0.1, 0.2, 0.4, 0.7, 1.0)))
    m = res.models["wrist"]
    assert isinstance(m, CableFrictionModel)
    th = np.linspace(-1.0, 1.0, 21)
    for w in (-1.0, -0.3, 0.3, 1.0):
        assert np.max(np.abs(m.evaluate(th, w) - friction.evaluate(th, w))) < 1e-3
    assert abs(m.a_c) < 1e-3 and m.a_f == pytest.approx(friction.a_f, rel=0.10)


# -- records, trials and the CLI keyed by joint -----------------------------------------


@pytest.fixture(scope="module")
def trials() -> dict[str, Any]:
    return {kind: run_trial(TrialConfig(scenario=kind, period_s=0.005, arm="three-joint"))
            for kind in ("ident-static", "ident-velocity")}


def test_ident_trial_columns_and_metrics_follow_the_joints(trials: dict[str, Any],
                                                           three: IdentResult) -> None:
    for res in trials.values():
        cols = set(res.record.columns)
        for j in THREE:
            assert {f"theta_f_{j}", f"omega_f_{j}", f"tau_d_f_{j}", f"i_f_{j}",
                    f"label_{j}"} <= cols, j
        assert "theta_f_pitch" not in cols and "label_pitch" not in cols
        assert tuple(res.metrics["models"]) == THREE
        assert tuple(res.metrics["residuals"]) == THREE
        assert res.metrics["models"]["elbow"] == three.models["elbow"].to_dict()
        json.dumps(res.metrics)
    vel = trials["ident-velocity"].record
    assert np.any(np.asarray(vel["label_elbow"]) >= 0)


@pytest.mark.parametrize("with_arm", [True, False])
def test_fit_from_records_of_a_three_joint_arm(trials: dict[str, Any], with_arm: bool) -> None:
    cols = {kind: {c: np.asarray(r.record[c]) for c in r.record.columns}
            for kind, r in trials.items()}
    fit = fit_from_records(cols["ident-static"], cols["ident-velocity"],
                           arm=THREE_JOINT_ARM if with_arm else None)
    assert tuple(fit["models"]) == THREE
    ref = trials["ident-velocity"].metrics["models"]
    for j in THREE:
        want = ref[j]
        got = {"form": want["form"], **fit["models"][j]}
        assert set(got) == set(want), j
        joint = THREE_JOINT_ARM.spec(j)
        th = np.linspace(joint.physics.theta_min, joint.physics.theta_max, 25)
        T, W = np.meshgrid(th, np.linspace(-0.8, 0.8, 33))
        from_trial = three_eval(want, T, W)
        assert np.max(np.abs(three_eval(got, T, W) - from_trial)) < \
            0.05 * np.max(np.abs(from_trial)), j
        assert len(fit["points"][j]["theta"]["x"]) >= 4


def three_eval(model: dict[str, Any], T: Any, W: Any) -> Any:
    cls = CableFrictionModel if model["form"] == "cable_friction" else GravityFrictionModel
    return cls(**{k: v for k, v in model.items() if k != "form"}).evaluate(T, W)


def test_fit_from_records_names_a_joint_of_no_preset(trials: dict[str, Any]) -> None:
    s = {c.replace("_elbow", "_forearm"): np.asarray(trials["ident-static"].record[c])
         for c in trials["ident-static"].record.columns}
    with pytest.raises(ConfigError, match="forearm"):
        fit_from_records(s, s)


def test_cli_identifies_the_chosen_arm(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str],
                                       three: IdentResult) -> None:
    # the procedure itself is tested above; here the CLI's path: the preset reaches
    # identify(), every joint is printed and saved
    seen: list[ArmParams] = []

    def fake_identify(arm: ArmParams) -> IdentResult:
        seen.append(arm)
        return three

    monkeypatch.setattr(ident_cli, "identify", fake_identify)
    out = tmp_path / "model.json"
    assert ident_cli.main(["--arm", "three-joint", "--json", "--out", str(out)]) == 0
    assert seen == [THREE_JOINT_ARM]
    summary = json.loads(capsys.readouterr().out)
    assert set(summary["models"]) == set(THREE)  # printed with sorted keys
    models = load_f_models(out, THREE)
    assert models == three.models
    assert ident_cli.main(["--arm", "three-joint"]) == 0
    text = capsys.readouterr().out
    assert all(line.split()[0] in THREE for line in text.splitlines())


# -- bad input: refused, named, before anything runs ------------------------------------


class _TableModel:
    """An f model of a family the identification does not know; counts evaluations."""

    form = "table"

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, theta: float, omega: float) -> float:
        self.calls += 1
        return 0.0


def _arm_with(joint: Joint) -> ArmParams:
    return DEFAULT_ARM.with_joint(joint)


def test_unknown_family_is_refused_before_anything_runs() -> None:
    table = _TableModel()
    arm = _arm_with(_joint("wrist", table))  # the last joint: earlier ones would run first
    calls = [
        lambda: identify(arm),
        lambda: run_static_test(arm),
        lambda: run_velocity_test(arm),
        lambda: run_ident_trial(TrialConfig(scenario="ident-static", period_s=0.005), arm=arm),
        lambda: fit_from_records({}, {}, arm=arm),
    ]
    for call in calls:
        with pytest.raises(ConfigError, match=r"joint 'wrist'.*physics\.f.*_TableModel"):
            call()
    assert table.calls == 0  # the simulated arm never evaluated it: nothing ran


def test_unknown_family_of_f_hat_is_named() -> None:
    joint = _joint("wrist", CableFrictionModel(a_f=0.004, b_f=50.0), f_hat=_TableModel())
    with pytest.raises(ConfigError, match=r"joint 'wrist'.*f_hat"):
        joint_form(joint)
    with pytest.raises(ConfigError, match="wrist"):
        identify(_arm_with(joint))


def test_fit_joint_refuses_an_unknown_form() -> None:
    with pytest.raises(ConfigError, match="'table'"):
        fit_joint("table", {}, {})


@pytest.mark.parametrize("settings, match", [
    (IdentSettings(static_deg={"wrist": (0.0, 10.0, 20.0, 30.0)}), r"\['wrist'\] not in the arm"),
    (IdentSettings(static_deg={"pitch": (20.0, 40.0, 60.0)}), r"'pitch' has 3 stand-still"),
    (IdentSettings(static_deg={"pitch": (0.0, 20.0, 40.0, 60.0)}), r"'pitch'.*outside"),
    (IdentSettings(static_step_deg=30.0), r"'pitch' has 2 stand-still"),
])
def test_bad_stand_still_angles_are_refused(settings: IdentSettings, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        identify(DEFAULT_ARM, settings)


def test_ident_settings_validate_the_override() -> None:
    with pytest.raises(ConfigError, match="static_deg"):
        IdentSettings(static_deg={"yaw": ()})
    with pytest.raises(ConfigError, match="static_deg"):
        IdentSettings(static_deg={"yaw": (0.0, math.nan)})
    with pytest.raises(ConfigError, match="static_step_deg"):
        IdentSettings(static_step_deg=0.0)
    assert IdentSettings(static_deg={"yaw": [10, 20]}).static_deg == {"yaw": (10.0, 20.0)}
