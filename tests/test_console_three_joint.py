"""Issue 12 "Proof" in the console: a three-joint arm (yaw, shoulder, elbow) end to end
through the Live page's plots and the Viser scene, in headless Chromium against a real
lab server on 127.0.0.1 with real node processes.

The operator picks the three-joint arm on the Live page and starts a real-time
interactive trial; the Live page plots the elbow's signals; the scene (through the
``/viser/`` relay) shows three joints per arm and poses the elbow; a drag of the scene's
gizmo sends three angles that move the leader's elbow; afterwards the run list and the
run page show the elbow's tracking error (without the seed's bound). Screenshots go to
``test-artifacts/``.
"""

from __future__ import annotations

import asyncio
import math
import threading
from typing import Any

import browser_helpers as bh
import numpy as np
import pytest

from encbilat.labproc import wait_until
from encbilat.plant.kinematics import chain_forward
from encbilat.plant.presets import THREE_JOINT_ARM
from server.scene import default_T_world_base
from server.scene_wire import ViserWireClient

pytestmark = pytest.mark.browser
browser, lab = bh.browser, bh.lab
shot, api = bh.shot, bh.api

T = 60_000  # ms: waits are for conditions, never fixed sleeps
ELBOW = "/arms/leader/yaw/shoulder/elbow"

PLOT_DRAWN = """(id) => {
  const b = document.querySelector(`#live-plots .plot-box[data-plot="${id}"]`);
  return !!(b && b.uplot && b.uplot.data[0].length > 5
    && b.uplot.data.slice(1).some((y) => y.some((v) => v != null)));
}"""


def _pitch_of(m: dict[str, Any]) -> float:
    w, _, y, _ = m["wxyz"]  # a rotation about y
    return 2.0 * math.atan2(y, w)


def test_arms_endpoint_serves_the_joints_with_limits(lab: Any) -> None:
    with api(lab) as c:
        arms = {a["name"]: a for a in c.get("/arms").json()["arms"]}
        cols = {m["name"] for m in c.get("/columns", params={"arm": "three-joint"}).json()[
            "columns"]}
    three = arms["three-joint"]
    assert [j["name"] for j in three["joints"]] == ["yaw", "shoulder", "elbow"]
    elbow = three["joints"][2]
    assert elbow["theta_min"] == pytest.approx(math.radians(20.0))
    assert elbow["theta_max"] == pytest.approx(math.radians(110.0))
    assert elbow["f_form"] == "gravity_friction"
    assert elbow["kinematics"] == {"axis": "pitch", "sign": -1.0, "origin": [0.3, 0.0, 0.0]}
    assert three["tool"] == [0.25, 0.0, 0.0]
    assert [j["name"] for j in arms["seed"]["joints"]] == ["yaw", "pitch"]
    assert {"theta_l_elbow", "tau_f_elbow"} <= cols


def test_three_joint_run_plots_the_elbow_and_the_scene_shows_three_joints(
        browser: Any, lab: Any) -> None:
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    page = ctx.new_page()
    page.set_default_timeout(T)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    names: set[str] = set()
    elbow_poses: list[float] = []

    def on_message(m: dict[str, Any]) -> None:
        if m.get("name"):
            names.add(m["name"])
        if m.get("type") == "SetOrientationMessage" and m.get("name") == ELBOW:
            elbow_poses.append(_pitch_of(m))

    bh.on_viser_messages(page, on_message)
    rid = None
    try:
        bh.login(page, lab)
        page.wait_for_selector("#trial-form")
        if page.inner_text("#scene-toggle") == "Show 3D":
            page.click("#scene-toggle")  # headless WebGL is software: the scene starts paused
        page.wait_for_selector("#trial-form select[name=arm] option[value='three-joint']",
                               state="attached")
        page.select_option("#trial-form select[name=arm]", "three-joint")
        page.select_option("#trial-form select[name=scenario]", "interactive")
        page.select_option("#trial-form select[name=kind]", "realtime")
        page.select_option("#trial-form select[name=mode]", "plain")
        page.fill("#trial-form input[name=duration_s]", "60")
        page.click("#start")
        page.wait_for_selector("#active-run a[href^='#/runs/']")
        rid = int(page.locator("#active-run a").first.get_attribute("href").rsplit("/", 1)[1])
        with api(lab) as c:
            run = c.get(f"/runs/{rid}").json()
            assert run["config"]["arm"] == "three-joint" and run["status"] == "running"
        # the Live page plots the elbow's angle and torque (leader and follower)
        for gid in ("theta-elbow", "tau_e-elbow", "theta-shoulder"):
            page.wait_for_function(PLOT_DRAWN, arg=gid, timeout=T)
        title = page.locator('#live-plots .plot-box[data-plot="theta-elbow"]').inner_text()
        assert "elbow" in title
        # the scene: three joints per arm, the elbow posed from the trial
        wait_until(lambda: {ELBOW, f"{ELBOW}/ee", "/arms/follower/yaw/shoulder/elbow"}
                   <= names, 60, "the three-joint arms in the scene")
        wait_until(lambda: any(abs(p - math.radians(60)) < 0.05 for p in elbow_poses), 60,
                   "the elbow posed near its 60° rest")
        with api(lab) as c:
            st = c.get("/scene").json()
        assert st["joints"] == ["yaw", "shoulder", "elbow"]
        assert set(st["pose"]["leader"]) == {"yaw", "shoulder", "elbow"}
        shot(page, "three-joint-01-live-elbow-plots-and-scene")

        # a drag of the gizmo (through the relay, as the scene's client does) gives the
        # operator three angles: the leader's elbow moves toward the dragged 1.3 rad
        want = (0.3, math.radians(45.0), 1.3)
        p = chain_forward(THREE_JOINT_ARM, want).tip + default_T_world_base("leader")[:3, 3]
        relay = lab.url.replace("http://", "ws://") + "/viser"

        async def drag() -> None:
            async with ViserWireClient(relay, {"Authorization": f"Bearer {lab.token}"}) as c:
                await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage", timeout=30)
                upd = {"name": "/target", "wxyz": [1.0, 0.0, 0.0, 0.0],
                       "position": [float(v) for v in p], "owner": ""}
                await c.send("TransformControlsDragStartMessage", name="/target", owner="")
                await c.send("TransformControlsUpdateMessage", **upd)
                await c.send("TransformControlsDragEndMessage", name="/target", owner="")
                await c.wait_for(lambda m: m["type"] == "SetOrientationMessage"
                                 and m["name"] == ELBOW and _pitch_of(m) > math.radians(63),
                                 timeout=40)

        # Playwright's sync API keeps an event loop on this thread: the client runs on one
        # of its own
        failure: list[BaseException] = []

        def run_drag() -> None:
            try:
                asyncio.run(asyncio.wait_for(drag(), 90))
            except BaseException as exc:  # handed to the test thread
                failure.append(exc)

        worker = threading.Thread(target=run_drag)
        worker.start()
        worker.join(120)
        assert not worker.is_alive() and not failure, failure
        with api(lab) as c:
            target = c.get("/scene").json()["last_target"]
        assert len(target) == 3
        np.testing.assert_allclose(chain_forward(THREE_JOINT_ARM, target).tip,
                                   chain_forward(THREE_JOINT_ARM, want).tip, atol=1e-6)
        shot(page, "three-joint-02-dragged-elbow")
        assert not errors, errors
    finally:
        if rid is not None:
            with api(lab) as c:
                c.post(f"/runs/{rid}/stop")
                wait_until(lambda: c.get(f"/runs/{rid}").json()["status"]
                           not in ("queued", "running"), 90, f"run {rid} to end")
    # the run list has a column per joint present; the run page an elbow row
    page.goto(lab.url + "/#/runs")
    page.wait_for_selector(
        "#runs-table button.sort[data-sort='metrics.tracking_error_max_deg.elbow']")
    page.goto(lab.url + f"/#/runs/{rid}")
    row = page.locator("tr[data-ref='tracking_error_max_deg.elbow']")
    row.wait_for()
    assert "—" in row.inner_text()  # no seed bound for the elbow
    yaw_row = page.locator("tr[data-ref='tracking_error_max_deg.yaw']").inner_text()
    assert "±1°" in yaw_row
    assert page.locator("tr[data-ref='tracking_error_max_deg.pitch']").count() == 0
    shot(page, "three-joint-03-run-page")
    ctx.close()


def test_replay_of_an_archived_three_joint_run_poses_at_the_stored_angles(lab: Any) -> None:
    with api(lab) as c:
        r = c.post("/runs", json={"scenario": "free-motion", "mode": "plain", "arm": "three-joint",
                                  "duration_s": 2.0, "tags": ["replay-3j"]})
        assert r.status_code == 201, r.text
        rid = int(r.json()["id"])
        wait_until(lambda: c.get(f"/runs/{rid}").json()["status"] not in ("queued", "running"),
                   120, f"run {rid} to end")
        js = c.get(f"/runs/{rid}/samples").json()
        arr = np.array([[np.nan if v is None else v for v in row] for row in js["rows"]],
                       dtype=float)
        cols = {name: arr[:, j] for j, name in enumerate(js["columns"])}
        assert "theta_l_elbow" in cols
        opened = c.post(f"/runs/{rid}/replay")
        assert opened.status_code == 201, opened.text
        sid = opened.json()["id"]
        try:
            for t_want in (0.37, 1.61):
                st = c.put(f"/replays/{sid}/cursor", json={"t": t_want}).json()
                k = st["index"]
                assert k == int(np.argmin(np.abs(cols["t"] - t_want)))
                assert st["joints"] == ["yaw", "shoulder", "elbow"]
                for arm, s in (("leader", "l"), ("follower", "f")):
                    for j in st["joints"]:
                        assert st["pose"][arm][j] == pytest.approx(cols[f"theta_{s}_{j}"][k],
                                                                   abs=1e-12)
                        assert st["pose"][arm][f"tau_e_{j}"] == pytest.approx(
                            cols[f"tau_{s}_{j}"][k], abs=1e-12)
        finally:
            c.delete(f"/replays/{sid}")
