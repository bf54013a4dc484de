"""3D replay of archived runs, in headless Chromium against a real lab server (issue 13).

One real ``encbilat serve`` for the module. Checked here: the run page opens a replay
(its own read-only viser scene under ``/viser-replay/<id>/``); scrubbing to a time
poses the replay scene's arms at the stored θ(t) of that sample (read back from the
scene's arm handles and from the scene messages a client of the relay receives);
stepping, clicking a plot and the plot cursor line; a viewer may replay and gets no
safety control; a replay while a real-time trial runs leaves the live scene and the
trial untouched. Screenshots go to ``test-artifacts/``.
"""

from __future__ import annotations

import asyncio
import math
import threading
from typing import Any

import browser_helpers as bh
import httpx
import numpy as np
import pytest

from encbilat.labproc import wait_until
from server.scene_wire import ViserWireClient

pytestmark = pytest.mark.browser
browser, lab = bh.browser, bh.lab
shot = bh.shot

T = 60_000  # ms: waits are for conditions, never fixed sleeps
STATE: dict[str, Any] = {}
VISIBLE_PLOT = "#run-plots .plot-box:not([hidden])"
SCENE_OFF = """for (const n of ['bootstrap-admin', 'replay-viewer'])
  localStorage.setItem('encbilat.scene.' + n, 'off');"""


api = bh.api


def new_page(browser: Any, lab: Any, token: str | None = None, hash_: str = "#/runs") -> Any:
    return bh.logged_in_page(browser, lab, token, hash_, init_script=SCENE_OFF, timeout_ms=T)


def stored(c: httpx.Client, rid: int) -> dict[str, np.ndarray]:
    js = c.get(f"/runs/{rid}/samples").json()
    arr = np.array([[np.nan if v is None else v for v in row] for row in js["rows"]],
                   dtype=float)
    return {name: arr[:, j] for j, name in enumerate(js["columns"])}


def finished_batch_run(c: httpx.Client, **over: Any) -> int:
    r = c.post("/runs", json={"scenario": "free-motion", "mode": "plain",
                              "duration_s": 2.0, "tags": ["replay"], **over})
    assert r.status_code == 201, r.text
    rid = int(r.json()["id"])
    wait_until(lambda: c.get(f"/runs/{rid}").json()["status"] not in ("queued", "running"),
               120, f"run {rid} to end")
    return rid


def assert_pose_is_sample(state: dict[str, Any], cols: dict[str, np.ndarray]) -> None:
    """The scene's arm handles hold exactly the stored sample at the cursor."""
    k = state["index"]
    assert state["t"] == pytest.approx(cols["t"][k], abs=1e-12)
    for arm, s in (("leader", "l"), ("follower", "f")):
        for ax in ("yaw", "pitch"):
            assert state["pose"][arm][ax] == pytest.approx(cols[f"theta_{s}_{ax}"][k], abs=1e-12)
            assert state["pose"][arm][f"tau_e_{ax}"] == pytest.approx(
                cols[f"tau_{s}_{ax}"][k], abs=1e-12)


@pytest.fixture(scope="module")
def admin(browser: Any, lab: Any) -> Any:
    pg = new_page(browser, lab)
    yield pg
    assert not pg.errors, pg.errors
    pg.context.close()


def test_replay_scrub_pose_equals_stored_theta(admin: Any, lab: Any) -> None:
    with api(lab) as c:
        rid = finished_batch_run(c, overrides={"yaw_amplitude_deg": 25.0})
        cols = stored(c, rid)
    n = len(cols["t"])
    assert n >= 50
    pg = admin
    pg.goto(f"{lab.url}/#/runs/{rid}")
    pg.wait_for_selector("#run-plots .plot-box:not([hidden]) .uplot")
    pg.click("#replay-open")
    pg.wait_for_selector("#replay-card[data-replay-id]")
    pg.wait_for_selector("#replay-scene")
    sid = pg.get_attribute("#replay-card", "data-replay-id")
    STATE["sid"] = sid
    # scrub to the sample nearest t = 1.23 s (the range input is in stored samples)
    t_want = 1.23
    k = int(np.argmin(np.abs(cols["t"] - t_want)))
    pg.evaluate("""(k) => { const s = document.querySelector('#replay-scrub');
        s.value = String(k); s.dispatchEvent(new Event('input', {bubbles: true})); }""", k)
    pg.wait_for_function("(k) => document.querySelector('#replay-card').dataset.index"
                         " === String(k)", arg=k)
    with api(lab) as c:
        st = c.get(f"/replays/{sid}").json()
    assert st["index"] == k and st["n"] == n and st["run_id"] == rid
    assert abs(st["t"] - t_want) <= 0.5 * float(np.median(np.diff(cols["t"]))) + 1e-9
    assert_pose_is_sample(st, cols)
    # the plots show the cursor at that time
    left = pg.evaluate("""(t) => { const u = document.querySelector(PLOT).uplot;
        const d = u.over.querySelector('.replay-cursor');
        return d && !d.hidden ? [parseFloat(d.style.left), u.valToPos(t, 'x')] : null; }"""
                       .replace("PLOT", repr(VISIBLE_PLOT)), float(cols["t"][k]))
    assert left is not None and left[0] == pytest.approx(left[1], abs=0.5)
    shot(pg, "replay-01-scrubbed")
    # step forward and back: one stored sample each
    pg.click("#replay-fwd")
    pg.wait_for_function("(k) => document.querySelector('#replay-card').dataset.index"
                         " === String(k + 1)", arg=k)
    with api(lab) as c:
        assert_pose_is_sample(c.get(f"/replays/{sid}").json(), cols)
    pg.click("#replay-back")
    pg.wait_for_function("(k) => document.querySelector('#replay-card').dataset.index"
                         " === String(k)", arg=k)
    # clicking a plot puts the scrubber at that time
    box = pg.locator("#run-plots .plot-box:not([hidden]) .u-over").first
    bb = box.bounding_box()
    assert bb is not None
    x = 0.25 * bb["width"]
    t_click = pg.evaluate(f"(x) => document.querySelector({VISIBLE_PLOT!r}).uplot"
                          ".posToVal(x, 'x')", x)
    box.click(position={"x": x, "y": 0.5 * bb["height"]})
    k2 = int(np.argmin(np.abs(cols["t"] - t_click)))
    pg.wait_for_function("(k) => document.querySelector('#replay-card').dataset.index"
                         " === String(k)", arg=k2)
    assert int(pg.input_value("#replay-scrub")) == k2
    with api(lab) as c:
        assert_pose_is_sample(c.get(f"/replays/{sid}").json(), cols)
    # play: the cursor moves on by itself, pause stops it
    pg.select_option("#replay-speed", "2")
    pg.click("#replay-play")
    pg.wait_for_function("(k) => Number(document.querySelector('#replay-card').dataset.index)"
                         " > k", arg=k2)
    pg.click("#replay-play")
    pg.wait_for_function("() => document.querySelector('#replay-card').dataset.playing === '0'")
    # the scene itself (viser's client in the iframe) has loaded through the relay
    pg.frame_locator("#replay-scene").locator("canvas").first.wait_for(timeout=T)
    shot(pg, "replay-02-scene")
    STATE["rid"], STATE["cols"] = rid, cols


def test_replay_scene_messages_carry_the_stored_pose(lab: Any) -> None:
    """What a client of the relay receives: the yaw frame's rotation is the stored θ."""
    rid, cols = STATE["rid"], STATE["cols"]
    with api(lab) as c:
        r = c.post(f"/runs/{rid}/replay")
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        k = len(cols["t"]) // 3
        st = c.put(f"/replays/{sid}/cursor", json={"index": k}).json()
        assert_pose_is_sample(st, cols)
    want = float(cols["theta_f_yaw"][k])
    url = lab.url.replace("http://", "ws://") + f"/viser-replay/{sid}"

    async def go() -> list[dict[str, Any]]:
        async with ViserWireClient(url, headers={"Authorization": f"Bearer {lab.token}"}) as wc:
            def is_pose(m: dict[str, Any]) -> bool:
                if m.get("type") != "SetOrientationMessage" or \
                        m.get("name") != "/arms/follower/yaw":
                    return False
                w, _, _, z = m["wxyz"]
                return math.isclose(2 * math.atan2(z, w), want, abs_tol=1e-6)
            await wc.wait_for(is_pose, 30)
            return wc.seen

    # Playwright's sync API keeps an event loop in this thread: run the client in another
    out: list[Any] = []
    th = threading.Thread(target=lambda: out.append(asyncio.run(asyncio.wait_for(go(), 60))))
    th.start()
    th.join(90)
    assert out, "the relay's client got no scene messages with the stored pose"
    seen = out[0]
    # a replay has no safety control: no E-STOP button, no drag gizmo
    assert not [m for m in seen if m.get("type") == "GuiButtonMessage"]
    assert not [m for m in seen if m.get("type") == "TransformControlsMessage"]
    with api(lab) as c:
        assert c.delete(f"/replays/{sid}").status_code == 204
        assert c.get(f"/replays/{sid}").status_code == 404


def test_replay_draws_the_contact_block_and_contact_from_the_stored_samples(lab: Any) -> None:
    with api(lab) as c:
        rid = finished_batch_run(c, scenario="hard-contact", duration_s=4.0)
        cols = stored(c, rid)
        assert "contact" in cols and cols["contact"].max() == 1, "the run never touched"
        r = c.post(f"/runs/{rid}/replay")
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        try:
            st = r.json()
            assert st["environment"]["kind"] == "hard"
            assert st["scene_environment"]["kind"] == "hard"
            assert st["scene_environment"]["angle_rad"] == pytest.approx(
                st["environment"]["angle_rad"])
            for k in (int(np.argmax(cols["contact"] == 1)), int(np.argmax(cols["contact"] == 0))):
                st = c.put(f"/replays/{sid}/cursor", json={"index": k}).json()
                assert_pose_is_sample(st, cols)
                touching = bool(cols["contact"][k] == 1)
                assert st["pose"]["follower"]["contact"] is touching
                assert st["scene_environment"]["contact"] is touching
        finally:
            c.delete(f"/replays/{sid}")


def test_viewer_may_replay_read_only_and_not_others_sessions(browser: Any, lab: Any) -> None:
    rid, cols = STATE["rid"], STATE["cols"]
    with api(lab) as c:
        r = c.post("/tokens", json={"name": "replay-viewer", "role": "viewer"})
        assert r.status_code == 201, r.text
        viewer_token = r.json()["token"]
    pg = new_page(browser, lab, viewer_token, f"#/runs/{rid}")
    try:
        pg.wait_for_selector("#run-plots .plot-box:not([hidden]) .uplot")
        pg.click("#replay-open")
        pg.wait_for_selector("#replay-card[data-replay-id]")
        sid = pg.get_attribute("#replay-card", "data-replay-id")
        pg.click("#replay-fwd")
        pg.wait_for_function("() => document.querySelector('#replay-card').dataset.index === '1'")
        with api(lab, viewer_token) as v:
            assert_pose_is_sample(v.get(f"/replays/{sid}").json(), cols)
            # someone else's replay is not found for the viewer
            assert v.get(f"/replays/{STATE['sid']}").status_code == 404
            assert v.put(f"/replays/{sid}/cursor", json={"t": 0.5, "index": 3}).status_code == 422
            assert v.put(f"/replays/{sid}/cursor", json={"index": 10**6}).status_code == 422
        pg.frame_locator("#replay-scene").locator("canvas").first.wait_for(timeout=T)
        shot(pg, "replay-03-viewer")
        # leaving the run page closes the viewer's replay
        pg.click("#nav a[data-page=runs]")
        pg.wait_for_selector("#runs-table")
        with api(lab, viewer_token) as v:
            wait_until(lambda: v.get(f"/replays/{sid}").status_code == 404, 30,
                       "the replay to close")
        assert not pg.errors, pg.errors
    finally:
        pg.context.close()


def test_replay_refuses_running_unknown_and_unauthenticated(lab: Any) -> None:
    with api(lab) as c:
        assert c.post("/runs/999999/replay").status_code == 404
        assert c.get("/replays/not-a-session-id").status_code == 404
    r = httpx.post(lab.url + f"/api/v1/runs/{STATE['rid']}/replay")
    assert r.status_code == 401
    r = httpx.get(lab.url + f"/viser-replay/{STATE['sid']}/")
    assert r.status_code == 401


def test_replay_while_a_realtime_trial_runs_leaves_it_untouched(lab: Any) -> None:
    rid, cols = STATE["rid"], STATE["cols"]
    with api(lab) as c:
        r = c.post("/runs", json={"scenario": "free-motion", "kind": "realtime", "mode": "plain",
                                  "duration_s": 30.0})
        assert r.status_code == 201, r.text
        live_id = int(r.json()["id"])
        try:
            wait_until(lambda: c.get(f"/runs/{live_id}").json()["status"] == "running", 60,
                       "the real-time trial to run")
            before = c.get("/scene").json()
            op = c.post(f"/runs/{rid}/replay")
            assert op.status_code == 201, op.text
            sid = op.json()["id"]
            for k in (0, len(cols["t"]) // 2, len(cols["t"]) - 1):
                assert_pose_is_sample(c.put(f"/replays/{sid}/cursor", json={"index": k}).json(),
                                      cols)
            after = c.get("/scene").json()
            run = c.get(f"/runs/{live_id}").json()
            assert run["status"] == "running"
            assert c.get("/safety").json()["safety"] == "normal"
            # the live scene got no drag target and is fed by the live trial only
            assert after["last_target"] == before["last_target"]
            assert after["rate"]["base_hz"] == before["rate"]["base_hz"]
            assert not any(e["kind"] in ("estop", "safe_hold") for e in run.get("events", []))
            # the live scene's arms do not sit at the replay's last pose
            last = len(cols["t"]) - 1
            assert not (math.isclose(after["pose"]["follower"]["yaw"],
                                     float(cols["theta_f_yaw"][last]), abs_tol=1e-12)
                        and math.isclose(after["pose"]["leader"]["yaw"],
                                         float(cols["theta_l_yaw"][last]), abs_tol=1e-12))
            assert c.delete(f"/replays/{sid}").status_code == 204
        finally:
            c.post(f"/runs/{live_id}/stop")
        wait_until(lambda: c.get(f"/runs/{live_id}").json()["status"] not in
                   ("queued", "running"), 120, "the real-time trial to end")
        assert c.get(f"/runs/{live_id}").json()["outcome"] in ("stopped", "completed")


def test_replays_are_limited_and_closed_on_delete(lab: Any) -> None:
    rid = STATE["rid"]
    opened: list[str] = []
    with api(lab) as c:
        try:
            for _ in range(10):
                r = c.post(f"/runs/{rid}/replay")
                if r.status_code == 429:
                    assert "replay_max_sessions" in r.json()["detail"]
                    break
                assert r.status_code == 201, r.text
                opened.append(r.json()["id"])
            else:
                raise AssertionError("10 replays opened: no limit")
            assert 1 <= len(opened) <= 4
        finally:
            for sid in opened:
                assert c.delete(f"/replays/{sid}").status_code == 204
        r = c.post(f"/runs/{rid}/replay")
        assert r.status_code == 201, r.text
        assert c.delete(f"/replays/{r.json()['id']}").status_code == 204
