"""Plant models of any arm (issue 12): ``{joint: {"form": ..., <coefficient>: number}}``.

Through a real ``encbilat serve`` with the real trial backend: a three-joint model is
stored and used, /models/fit fits three-joint identification runs with every joint in
its form, a run whose arm a model does not cover (a joint missing, or of another form)
is refused with a 422 naming the joint before anything starts, the seed's form-less
yaw/pitch shape (bodies and stored rows) still works, and every bad input is a 422
naming the field. Plus the library checks behind it.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from test_server_fakes import LabServer, wait_run

from encbilat.errors import ConfigError
from encbilat.plant.nonlinear import (
    TRUE_F_PITCH,
    TRUE_F_YAW,
    check_joint_coefficients,
    check_model_coefficients,
    model_from_dict,
)
from encbilat.plant.presets import DEFAULT_ARM, THREE_JOINT_ARM
from encbilat.trial.ident import models_for_arm

YAW = {"a_c": 0.06, "b_c": 0.01, "a_f": 0.015, "b_f": 40.0, "c_f": 0.0, "d_f": 0.0}
GRAV = {"a_g": 0.05, "b_g": 1.0, "c_g": -1.5708, "a_f": 0.005, "b_f": 50.0, "c_f": 0.0,
        "d_f": 0.01, "e_f": 0.0}
SEED_SHAPE = {"yaw": YAW, "pitch": GRAV}
"""The seed's two-joint body, without forms (what clients sent before issue 12)."""
THREE = {"yaw": {"form": "cable_friction", **YAW},
         "shoulder": {"form": "gravity_friction", **GRAV},
         "elbow": {"form": "gravity_friction", **GRAV, "a_g": 0.02}}
"""A complete model of the three-joint arm."""
RUN = {"scenario": "free-motion", "mode": "plain", "period_s": 0.02, "duration_s": 0.2}


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    server = LabServer(tmp_path_factory.mktemp("jointslab"),
                       backend="server.trials:EncbilatTrialBackend").start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture()
def op(lab: LabServer) -> Iterator[httpx.Client]:
    with lab.client(lab.admin_token) as c:
        yield c


def _store(c: httpx.Client, coefficients: Any, name: str = "m") -> httpx.Response:
    # raw JSON: NaN/Infinity reach the server as a client would send them
    return c.post("/models", content=json.dumps({"name": name, "coefficients": coefficients}),
                  headers={"Content-Type": "application/json"})


@pytest.fixture(scope="module")
def ident_runs(lab: LabServer) -> dict[str, Any]:
    with lab.client(lab.admin_token) as c:
        out = {}
        for key, kind, arm in (("static", "ident-static", "three-joint"),
                               ("velocity", "ident-velocity", "three-joint"),
                               ("seed-static", "ident-static", "seed")):
            r = c.post("/runs", json={"scenario": kind, "mode": "plain", "period_s": 0.005,
                                      "arm": arm})
            assert r.status_code == 201, r.text
            out[key] = wait_run(c, r.json()["id"], timeout=300)
            assert out[key]["status"] == "completed", out[key]
        return out


# -- storing -----------------------------------------------------------------------------


def test_a_three_joint_model_is_stored_and_runs_its_arm(op: httpx.Client) -> None:
    r = _store(op, THREE, "three")
    assert r.status_code == 201, r.text
    model = op.get(f"/models/{r.json()['id']}").json()
    assert model["coefficients"] == THREE
    run = wait_run(op, op.post("/runs", json={**RUN, "arm": "three-joint",
                                              "model_id": model["id"]}).json()["id"])
    assert run["status"] == "completed", run
    assert run["config"]["plant_model"]["id"] == model["id"]


def test_the_seed_shape_is_still_accepted_and_stored_with_forms(op: httpx.Client) -> None:
    r = _store(op, SEED_SHAPE, "seed-shape")
    assert r.status_code == 201, r.text
    stored = r.json()["coefficients"]
    assert stored == {"yaw": {"form": "cable_friction", **YAW},
                      "pitch": {"form": "gravity_friction", **GRAV}}
    run = wait_run(op, op.post("/runs", json={**RUN, "model_id": r.json()["id"]}).json()["id"])
    assert run["status"] == "completed", run


def test_a_stored_form_less_row_still_runs(lab: LabServer, op: httpx.Client) -> None:
    # a row a server stored before issue 12 (no "form" keys)
    with sqlite3.connect(lab.db) as conn:
        mid = conn.execute(
            "INSERT INTO plant_models (created, name, coefficients, is_default, notes, "
            "operator) VALUES ('2026-01-01', 'old-row', ?, 0, '', 'x')",
            [json.dumps(SEED_SHAPE)]).lastrowid
    run = wait_run(op, op.post("/runs", json={**RUN, "model_id": mid}).json()["id"])
    assert run["status"] == "completed", run
    assert op.post(f"/models/{mid}/default").status_code == 200
    op.delete("/models/default")


def test_extra_joints_of_a_model_are_ignored(op: httpx.Client) -> None:
    # one model for both arms: each run takes its arm's joints
    both = {**THREE, "pitch": {"form": "gravity_friction", **GRAV}}
    mid = _store(op, both, "both-arms").json()["id"]
    for arm in ("seed", "three-joint"):
        run = wait_run(op, op.post("/runs", json={**RUN, "arm": arm,
                                                  "model_id": mid}).json()["id"])
        assert run["status"] == "completed", (arm, run)


# -- a run's arm must be covered ------------------------------------------------------------


@pytest.mark.parametrize(("coefficients", "arm", "joint"), [
    (SEED_SHAPE, "three-joint", "shoulder"),
    (THREE, "seed", "pitch"),
    ({k: v for k, v in THREE.items() if k != "elbow"}, "three-joint", "elbow"),
    ({**THREE, "shoulder": {"form": "cable_friction", **YAW}}, "three-joint", "shoulder"),
    ({"yaw": {"form": "gravity_friction", **GRAV}, "pitch": {"form": "gravity_friction", **GRAV}},
     "seed", "yaw"),
])
def test_a_model_that_misses_or_mistypes_a_joint_is_refused(
        op: httpx.Client, coefficients: dict[str, Any], arm: str, joint: str) -> None:
    r = _store(op, coefficients)
    assert r.status_code == 201, r.text
    n_runs = op.get("/runs").json()["total"]
    r = op.post("/runs", json={**RUN, "arm": arm, "model_id": r.json()["id"]})
    assert r.status_code == 422, r.text
    assert f"'{joint}'" in r.json()["detail"] or f"coefficients.{joint}" in r.json()["detail"]
    assert op.get("/runs").json()["total"] == n_runs  # nothing started


def test_a_default_model_must_cover_the_run_arm_too(op: httpx.Client) -> None:
    mid = _store(op, THREE, "three-default").json()["id"]
    assert op.post(f"/models/{mid}/default").status_code == 200
    try:
        r = op.post("/runs", json=RUN)  # the seed arm has a pitch the model lacks
        assert r.status_code == 422 and "'pitch'" in r.json()["detail"], r.text
        run = wait_run(op, op.post("/runs", json={**RUN, "arm": "three-joint"}).json()["id"])
        assert run["status"] == "completed", run
        assert run["config"]["plant_model"]["id"] == mid
        # the real-time nodes compensate their own f̂: the default model is not theirs
        # and does not refuse a seed-arm real-time run
        r = op.post("/runs", json={**RUN, "kind": "realtime", "duration_s": 2.0})
        assert r.status_code == 201, r.text
        rt = wait_run(op, r.json()["id"], timeout=120)
        assert "plant_model" not in rt["config"], rt["config"]
    finally:
        op.delete("/models/default")


# -- bad inputs: 422 naming the field --------------------------------------------------------


def _patch(joint: str, **changes: Any) -> dict[str, Any]:
    c = json.loads(json.dumps(THREE))
    for k, v in changes.items():
        if v is None:
            c[joint].pop(k)
        else:
            c[joint][k] = v
    return c


@pytest.mark.parametrize(("coefficients", "loc", "words"), [
    (_patch("elbow", form="spring"), ["body", "coefficients", "elbow"], "form"),
    (_patch("elbow", form=None), ["body", "coefficients", "elbow"], "form"),
    (_patch("elbow", zz=1.0), ["body", "coefficients", "elbow", "zz"], "Extra"),
    (_patch("elbow", e_f=None), ["body", "coefficients", "elbow", "e_f"], "required"),
    (_patch("shoulder", a_g=float("nan")), ["body", "coefficients", "shoulder", "a_g"],
     "finite"),
    (_patch("yaw", b_f=float("inf")), ["body", "coefficients", "yaw", "b_f"], "finite"),
    (_patch("elbow", a_g=1e6), ["body", "coefficients", "elbow", "a_g"], "less than"),
    (_patch("elbow", a_g="big"), ["body", "coefficients", "elbow", "a_g"], "number"),
    # a gravity joint sent with the cable form: the cable form has no a_g
    (_patch("elbow", form="cable_friction"), ["body", "coefficients", "elbow", "a_g"],
     "Extra"),
    ({**THREE, "Elbow2": THREE["elbow"]}, ["body", "coefficients", "Elbow2", "[key]"],
     "pattern"),
    ({**THREE, "2nd": THREE["elbow"]}, ["body", "coefficients", "2nd", "[key]"], "pattern"),
    ({**THREE, "wrist": 1.0}, ["body", "coefficients", "wrist"], "dictionary"),
    ({}, ["body", "coefficients"], "at least 1"),
    ([], ["body", "coefficients"], "dictionary"),
    ({"yaw": YAW, "shoulder": THREE["shoulder"]}, ["body", "coefficients", "pitch"], "pitch"),
])
def test_bad_models_are_422_naming_the_field(op: httpx.Client, coefficients: Any,
                                             loc: list[str], words: str) -> None:
    before = len(op.get("/models").json())
    r = _store(op, coefficients)
    assert r.status_code == 422, r.text
    errors = [e for e in r.json()["detail"] if e["loc"] == loc]
    assert errors, r.json()
    assert any(words.lower() in e["msg"].lower() for e in errors), errors
    assert len(op.get("/models").json()) == before


def test_openapi_documents_the_per_joint_forms(lab: LabServer) -> None:
    doc = httpx.get(lab.url + "/openapi.json").json()
    schemas = doc["components"]["schemas"]
    props = schemas["ModelCoefficients"]["patternProperties"]
    (per_joint,) = props.values()
    assert per_joint["discriminator"]["propertyName"] == "form"
    assert set(per_joint["discriminator"]["mapping"]) == {"cable_friction", "gravity_friction"}
    assert "a_g" in schemas["GravityFrictionCoefficients"]["required"]
    examples = schemas["ModelCreate"]["properties"]["coefficients"]["examples"]
    assert {"yaw", "pitch"} in [set(e) for e in examples]
    assert {"yaw", "shoulder", "elbow"} in [set(e) for e in examples]


# -- /models/fit on the three-joint arm -------------------------------------------------------


def test_fit_three_joint_runs(op: httpx.Client, ident_runs: dict[str, Any]) -> None:
    s, v = ident_runs["static"]["id"], ident_runs["velocity"]["id"]
    r = op.post("/models/fit", json={"static_run_id": s, "velocity_run_id": v,
                                     "name": "three-fit"})
    assert r.status_code == 201, r.text
    fit = r.json()
    assert fit["arm"] == "three-joint"
    stored = fit["model"]["coefficients"]
    assert list(stored) == ["yaw", "shoulder", "elbow"]
    assert [c["form"] for c in stored.values()] == ["cable_friction", "gravity_friction",
                                                    "gravity_friction"]
    assert stored == fit["models"]
    assert op.get(f"/models/{fit['model']['id']}").json()["coefficients"] == stored
    # the server's fit of the stored (cut) records is the trial's own fit, as functions
    ref = ident_runs["velocity"]["metrics"]["models"]
    for joint in THREE:
        spec = THREE_JOINT_ARM.spec(joint)
        th = np.linspace(spec.physics.theta_min, spec.physics.theta_max, 25)
        T, W = np.meshgrid(th, np.linspace(-0.8, 0.8, 33))
        want = model_from_dict(ref[joint]).evaluate(T, W)
        got = model_from_dict(stored[joint]).evaluate(T, W)
        assert np.max(np.abs(got - want)) < 0.05 * np.max(np.abs(want)), joint
    # and the fitted model drives a three-joint trial
    run = wait_run(op, op.post("/runs", json={**RUN, "arm": "three-joint",
                                              "model_id": fit["model"]["id"]}).json()["id"])
    assert run["status"] == "completed", run


def test_fit_refuses_runs_on_different_arms(op: httpx.Client,
                                            ident_runs: dict[str, Any]) -> None:
    n_models = len(op.get("/models").json())
    r = op.post("/models/fit", json={"static_run_id": ident_runs["seed-static"]["id"],
                                     "velocity_run_id": ident_runs["velocity"]["id"]})
    assert r.status_code == 422, r.text
    assert "velocity_run_id" in r.text and "same arm" in r.text
    assert len(op.get("/models").json()) == n_models


# -- the library checks -------------------------------------------------------------------


def test_library_checks_by_form_not_by_name() -> None:
    assert check_joint_coefficients("elbow", TRUE_F_PITCH.to_dict()) == TRUE_F_PITCH
    assert check_joint_coefficients("pitch", TRUE_F_PITCH.coefficients()) == TRUE_F_PITCH
    with pytest.raises(ConfigError, match=r"coefficients\.elbow\.form: missing"):
        check_joint_coefficients("elbow", TRUE_F_PITCH.coefficients())
    with pytest.raises(ConfigError, match=r"coefficients\.elbow\.form: unknown form 'zero'"):
        check_joint_coefficients("elbow", {"form": "zero"})
    with pytest.raises(ConfigError, match=r"lower-case identifier"):
        check_joint_coefficients("Elbow", TRUE_F_PITCH.to_dict())
    with pytest.raises(ConfigError, match=r"coefficients\.pitch: missing"):
        check_model_coefficients({"yaw": TRUE_F_YAW.coefficients()})
    with pytest.raises(ConfigError, match=r"non-empty"):
        check_model_coefficients({})
    models = check_model_coefficients({"elbow": TRUE_F_PITCH.to_dict()})
    assert models == {"elbow": TRUE_F_PITCH}


def test_models_for_arm_covers_the_arm_and_ignores_the_rest() -> None:
    three = {j: (TRUE_F_YAW if j == "yaw" else TRUE_F_PITCH).to_dict()
             for j in THREE_JOINT_ARM.names}
    got = models_for_arm({**three, "wrist": TRUE_F_PITCH.to_dict()}, THREE_JOINT_ARM)
    assert tuple(got) == THREE_JOINT_ARM.names
    with pytest.raises(ConfigError, match=r"joint 'pitch'"):
        models_for_arm(three, DEFAULT_ARM)
    with pytest.raises(ConfigError, match=r"coefficients\.elbow are of form 'cable_friction'"):
        models_for_arm({**three, "elbow": TRUE_F_YAW.to_dict()}, THREE_JOINT_ARM)
