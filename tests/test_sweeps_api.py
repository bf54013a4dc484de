"""Sweeps over the REST API (real uvicorn, fake trial backend): create, view, cancel,
bad grids, auth; plus the grid expansion itself."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from typing import Any

import httpx
import pytest
from test_server_fakes import LabServer, wait_for

from server import sweeps as sw

BASE = {"scenario": "free-motion", "mode": "plain", "duration_s": 0.2}


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory):
    server = LabServer(tmp_path_factory.mktemp("lab"),
                       env={"ENCBILAT_MAX_SWEEP_POINTS": "32"}).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def tokens(lab: LabServer) -> dict[str, str]:
    return {"viewer": lab.make_token("viewer", "v"), "operator": lab.make_token("operator", "o")}


@pytest.fixture(scope="module")
def op(lab: LabServer, tokens: dict[str, str]):
    with lab.client(tokens["operator"]) as c:
        yield c


def wait_sweep(c: httpx.Client, sid: int, timeout: float = 60) -> dict[str, Any]:
    return wait_for(lambda: (v := c.get(f"/sweeps/{sid}").json())["status"] != "running"
                    and v, timeout)


def db_runs(lab: LabServer, sid: int) -> list[tuple]:
    with sqlite3.connect(lab.db) as con:
        return con.execute("SELECT id, sweep_index, status, config FROM runs WHERE "
                           "sweep_id = ? ORDER BY sweep_index", [sid]).fetchall()


def test_expand_grid_product_and_zip() -> None:
    grid = {"group": ["safe-128", "ffdhe2048"], "period_s": [0.001, 0.005, 0.02]}
    pts = sw.expand_grid(grid)
    assert len(pts) == sw.count_points(grid) == 6
    assert pts[0] == {"group": "safe-128", "period_s": 0.001}
    assert pts[-1] == {"group": "ffdhe2048", "period_s": 0.02}
    assert len({tuple(p.items()) for p in pts}) == 6
    z = sw.expand_grid({"seed": [1, 2], "overrides.block_stiffness": [100, 200]}, "zip")
    assert z == [{"seed": 1, "overrides.block_stiffness": 100},
                 {"seed": 2, "overrides.block_stiffness": 200}]
    assert sw.apply_point({"overrides": {"a": 1}, "seed": 0}, z[1]) == {
        "overrides": {"a": 1, "block_stiffness": 200}, "seed": 2}
    with pytest.raises(sw.GridError) as exc:
        sw.count_points({"seed": [1, 2], "period_s": [0.01]}, "zip")
    assert exc.value.loc == ("grid", "period_s")
    with pytest.raises(sw.GridError) as exc:
        sw.count_points({"colour": [1]})
    assert exc.value.loc == ("grid", "colour")


def test_sweep_runs_every_point_once_with_tags_and_metrics(lab: LabServer,
                                                           op: httpx.Client) -> None:
    r = op.post("/sweeps", json={
        "base": {**BASE, "tags": ["mine"]}, "name": "amp x mode",
        "grid": {"overrides.amplitude": [0.1, 0.2, 0.4], "mode": ["plain", "encrypted"]},
        "tags": ["study"]})
    assert r.status_code == 201, r.text
    created = r.json()
    sid = created["id"]
    assert created["n_points"] == 6 and created["fields"] == ["overrides.amplitude", "mode"]
    v = wait_sweep(op, sid)
    assert v["status"] == "completed" and v["progress"] == 1.0
    assert v["counts"] == {"completed": 6} and v["outcomes"] == {"completed": 6}
    rows = db_runs(lab, sid)
    assert [row[1] for row in rows] == list(range(6))  # one run per point, none twice
    assert len({row[0] for row in rows}) == 6
    for p in v["points"]:
        run = op.get(f"/runs/{p['run_id']}").json()
        assert run["sweep_id"] == sid and run["sweep_index"] == p["index"]
        assert run["mode"] == p["point"]["mode"]
        assert run["config"]["overrides"]["amplitude"] == p["point"]["overrides.amplitude"]
        assert set(run["tags"]) == {"mine", "study", f"sweep:{sid}"}
        assert p["metrics"]["steps"] == 10
        assert p["metrics"]["tracking_error_max_deg.yaw"] == pytest.approx(
            run["metrics"]["tracking_error_max_deg"]["yaw"])
    # larger amplitude -> larger tracking error (the fake's error is 1 % of the angle)
    errs = {p["point"]["overrides.amplitude"]: p["metrics"]["tracking_error_max_deg.yaw"]
            for p in v["points"] if p["point"]["mode"] == "plain"}
    assert errs[0.1] < errs[0.2] < errs[0.4]
    assert "tracking_error_max_deg.yaw" in v["metric_columns"]
    listed = op.get("/sweeps").json()
    assert listed["items"][0]["id"] == sid and listed["items"][0]["n_points"] == 6
    assert op.get("/runs", params={"tag": f"sweep:{sid}"}).json()["total"] == 6
    assert op.delete(f"/sweeps/{sid}").status_code == 409  # nothing left to cancel


def test_cancel_sweep_keeps_finished_points_and_cancels_the_rest(
        lab: LabServer, op: httpx.Client) -> None:
    slow = {**BASE, "duration_s": 2.0, "overrides": {"sleep_s": 0.02}}
    r = op.post("/sweeps", json={"base": slow, "grid": {"seed": [1, 2, 3, 4, 5]}})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    wait_for(lambda: op.get(f"/sweeps/{sid}").json()["counts"].get("running"))
    res = op.delete(f"/sweeps/{sid}")
    assert res.status_code == 200, res.text
    body = res.json()
    assert len(body["cancelled_runs"]) + len(body["running_runs"]) >= 4
    v = wait_sweep(op, sid)
    assert v["status"] == "cancelled" and v["cancelled_by"]
    statuses = [p["status"] for p in v["points"]]
    assert statuses.count("cancelled") == len(body["cancelled_runs"]) >= 3
    # the running point was left to finish (cancel = the points not yet run)
    assert statuses.count("completed") == 5 - statuses.count("cancelled")
    for p in v["points"]:
        if p["status"] == "cancelled":
            run = op.get(f"/runs/{p['run_id']}").json()
            assert run["n_samples"] == 0 and "before it started" in run["incomplete_reason"]
    assert len(db_runs(lab, sid)) == 5


def test_cancel_with_stop_running(op: httpx.Client) -> None:
    slow = {**BASE, "duration_s": 60.0, "overrides": {"sleep_s": 0.01}}
    sid = op.post("/sweeps", json={"base": slow, "grid": {"seed": [1, 2]}}).json()["id"]
    wait_for(lambda: op.get(f"/sweeps/{sid}").json()["counts"].get("running"))
    body = op.delete(f"/sweeps/{sid}", params={"stop_running": True}).json()
    assert len(body["stopping_runs"]) == 1 and len(body["cancelled_runs"]) == 1
    v = wait_sweep(op, sid)
    assert sorted(p["status"] for p in v["points"]) == ["cancelled", "stopped"]


def _count_sweeps(lab: LabServer) -> tuple[int, int]:
    with sqlite3.connect(lab.db) as con:
        return (con.execute("SELECT count(*) FROM sweeps").fetchone()[0],
                con.execute("SELECT count(*) FROM runs").fetchone()[0])


@pytest.mark.parametrize(("body", "loc", "text"), [
    ({"grid": {"colour": ["red"]}}, ["body", "grid", "colour"], "unknown grid field"),
    ({"grid": {"period_s": []}}, ["body", "grid", "period_s"], "empty"),
    ({"grid": {}}, ["body", "grid"], "grid is empty"),
    ({"grid": {"seed": list(range(20)), "period_s": [0.01, 0.02]}}, ["body", "grid"],
     "max_sweep_points"),
    ({"grid": {"seed": [1, 2], "period_s": [0.01]}, "combine": "zip"},
     ["body", "grid", "period_s"], "same length"),
    ({"grid": {"period_s": [0.01, 5.0]}}, ["body", "grid", "period_s"], "point 1"),
    ({"grid": {"group": ["safe-128", "rsa"]}}, ["body", "grid", "group"], "point 1"),
    ({"grid": {"overrides.colour": [1]}}, ["body", "grid", "overrides.colour"],
     "unknown override"),
    ({"grid": {"tags": [["a"]]}}, ["body", "grid", "tags"], ""),
    ({"grid": {"seed": [1]}, "base": {**BASE, "kind": "realtime"}}, ["body", "base", "kind"],
     "batch"),
    ({"grid": {"seed": [1]}, "base": {**BASE, "colour": 1}}, ["body", "base", "colour"], ""),
    ({"grid": {"seed": [1]}, "base": {**BASE, "tags": 5}}, ["body", "base", "tags"], ""),
    ({"grid": {"seed": [1]}, "base": {**BASE, "tags": ["bad tag"]}}, ["body", "base", "tags"],
     ""),
    ({"grid": {"seed": [1]}, "base": {**BASE, "tags": [f"b{i}" for i in range(20)]},
      "tags": [f"s{i}" for i in range(12)]}, ["body", "tags"], "at most 32 tags"),
    ({"grid": {"seed": [1]}, "base": {**BASE, "duration_s": 1e6}},
     ["body", "base", "duration_s"], "max_duration_s"),
    ({"grid": {"mode": ["encrypted"], "gamma_c": [1e30]},
      "base": {**BASE, "group": "safe-64"}}, ["body", "grid", "mode"], "overflow"),
])
def test_bad_grids_are_422_naming_the_field_and_store_nothing(
        lab: LabServer, op: httpx.Client, body: dict, loc: list, text: str) -> None:
    before = _count_sweeps(lab)
    r = op.post("/sweeps", json={"base": BASE, **body})
    assert r.status_code == 422, r.text
    locs = [e["loc"] for e in r.json()["detail"]]
    assert any(lc[:len(loc)] == loc for lc in locs), locs
    assert text in r.json()["message"]
    assert _count_sweeps(lab) == before


def test_sweep_auth(lab: LabServer, tokens: dict[str, str], op: httpx.Client) -> None:
    sid = op.post("/sweeps", json={"base": BASE, "grid": {"seed": [1]}}).json()["id"]
    with lab.client(tokens["viewer"]) as v:
        assert v.get("/sweeps").status_code == 200
        assert v.get(f"/sweeps/{sid}").status_code == 200
        assert v.post("/sweeps", json={"base": BASE, "grid": {"seed": [1]}}).status_code == 403
        assert v.delete(f"/sweeps/{sid}").status_code == 403
    with lab.client(None) as anon:
        assert anon.get("/sweeps").status_code == 401
        assert anon.get(f"/sweeps/{sid}").status_code == 401
    assert op.get("/sweeps/999999").status_code == 404
    assert op.delete("/sweeps/999999").status_code == 404
    wait_sweep(op, sid)


def _cli(lab: LabServer, token: str, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "ENCBILAT_TOKEN": token, "ENCBILAT_URL": lab.url}
    return subprocess.run([sys.executable, "-m", "encbilat.cli", "sweep", *args], env=env,
                          capture_output=True, text=True, timeout=120)


def test_cli_sweep_json_and_table(lab: LabServer, tokens: dict[str, str]) -> None:
    res = _cli(lab, tokens["operator"], "--base", "scenario=free-motion,mode=plain",
               "--base", "duration_ms=200", "--grid", "period_ms=10,20",
               "--grid", "overrides.amplitude=0.1,0.3", "--name", "cli", "--json")
    assert res.returncode == 0, res.stderr
    sw = json.loads(res.stdout)
    assert sw["status"] == "completed" and sw["n_points"] == 4 and sw["name"] == "cli"
    assert sw["fields"] == ["period_s", "overrides.amplitude"]
    assert [p["point"]["period_s"] for p in sw["points"]] == [0.01, 0.01, 0.02, 0.02]
    assert [p["metrics"]["steps"] for p in sw["points"]] == [20, 20, 10, 10]
    assert "100.0%" in res.stderr and "4/4 points" in res.stderr  # the progress bar
    res = _cli(lab, tokens["operator"], "--base", "scenario=free-motion,mode=plain",
               "--base", "duration_s=0.1", "--grid", "seed=1,2", "--zip",
               "--grid", "overrides.amplitude=0.1,0.2")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0].split()[:4] == ["#", "seed", "overrides.amplitude", "outcome"]
    assert len(lines) == 3 and all("completed" in ln for ln in lines[1:])


def test_cli_sweep_refusals(lab: LabServer, tokens: dict[str, str]) -> None:
    res = _cli(lab, tokens["operator"], "--base", "scenario=free-motion,mode=plain",
               "--grid", "colour=red,blue")
    assert res.returncode == 2 and "grid.colour" in res.stderr, res.stderr
    res = _cli(lab, tokens["viewer"], "--base", "scenario=free-motion", "--grid", "seed=1")
    assert res.returncode == 2 and "operator" in res.stderr
    res = _cli(lab, "", "--grid", "seed=1")
    assert res.returncode == 2 and "ENCBILAT_TOKEN" in res.stderr
    res = _cli(lab, tokens["operator"], "--grid", "period_ms=a,b")
    assert res.returncode == 2 and "period_ms" in res.stderr
