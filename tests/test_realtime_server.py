"""Real-time trials through the lab server: real uvicorn, real node processes on loopback.

One server (a subprocess on a temp DB) serves every test of this module; each test
runs its own encrypted real-time trial (safe-128, T = 10 ms) with two
``encbilat node`` processes and watches it through the live WebSocket, the REST API
and the ``/viser/`` relay.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import numpy as np
import pytest
import websockets.sync.client
from test_server_fakes import LabServer, wait_for, wait_run

from encbilat.node.safety import SafetyState
from encbilat.plant.kinematics import forward
from encbilat.record import NodeRecord, TrialRecord
from server.live import LiveMessage
from server.scene import default_T_world_base
from server.scene_wire import ViserWireClient

RT = {"kind": "realtime", "mode": "encrypted", "group": "safe-128", "period_s": 0.01}
KEY_FIELDS = {"id", "run_id", "node", "group", "epoch", "fingerprint", "created", "retired"}


# ``lab``: the real lab server of tests/conftest.py (one per module).


@pytest.fixture(scope="module")
def op(lab: LabServer) -> Iterator[httpx.Client]:
    with lab.client(lab.make_token("operator", "rt-operator")) as c:
        yield c


class LiveFeed:
    """Collects the live WebSocket's JSON snapshots in a background thread."""

    def __init__(self, lab: LabServer, token: str) -> None:
        url = lab.url.replace("http://", "ws://") + "/api/v1/live"
        self.ws = websockets.sync.client.connect(
            url, additional_headers={"Authorization": f"Bearer {token}"})
        self.states: list[dict[str, Any]] = []
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        try:
            for msg in self.ws:
                self.states.append(json.loads(msg))
        except websockets.exceptions.ConnectionClosed:
            pass

    def wait(self, pred: Callable[[dict[str, Any]], bool], timeout: float = 30.0
             ) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            states = self.states[seen:]
            seen += len(states)
            for s in states:
                if pred(s):
                    return s
            time.sleep(0.02)
        raise TimeoutError(f"no matching live state; last: {self.states[-1:]}")

    def close(self) -> None:
        self.ws.close()
        self._thread.join(5)


def active(rid: int, **want: Any) -> Callable[[dict[str, Any]], bool]:
    def pred(s: dict[str, Any]) -> bool:
        a = s.get("active") or {}
        return a.get("run_id") == rid and all(a.get(k) == v for k, v in want.items())
    return pred


def start_rt(c: httpx.Client, **body: Any) -> int:
    r = c.post("/runs", json={"scenario": "free-motion", **RT, **body})
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["kind"] == "realtime" and run["status"] == "running"
    return int(run["id"])


def node_records(lab: LabServer, rid: int) -> dict[str, NodeRecord]:
    run_dir = lab.tmp / "nodes" / f"run-{rid}"
    return {r: NodeRecord.from_npz(run_dir / f"{r}.npz") for r in ("leader", "follower")}


def walk_keys(obj: Any) -> Iterator[str]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield str(k)
            yield from walk_keys(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from walk_keys(v)


def test_realtime_trial_on_websocket_then_stop(lab: LabServer, op: httpx.Client) -> None:
    token = op.headers["Authorization"].split()[1]
    feed = LiveFeed(lab, token)
    try:
        rid = start_rt(op, duration_s=60)
        run = op.get(f"/runs/{rid}").json()
        assert run["period_s"] == pytest.approx(0.01) and run["group"] == "safe-128"
        s = feed.wait(active(rid, safety="running", epoch_l=0, epoch_f=0))["active"]
        for side in ("l", "f"):
            for ax in ("yaw", "pitch"):
                assert math.isfinite(s[f"theta_{side}_{ax}"]), s
                assert f"tau_{side}_{ax}" in s and f"i_{side}_{ax}" in s
            assert s[f"safety_{side}"] == "running"
            assert len(s[f"fingerprint_{side}"]) >= 8
        assert s["kind"] == "realtime" and s["step"] >= 0
        # A few seconds of live states from a trial that moves.
        feed.wait(lambda st: (st.get("active") or {}).get("t", 0) > 2.0, timeout=30)
        live = [st["active"] for st in feed.states if (st.get("active") or {}).get("run_id")
                == rid]
        yaws = [a["theta_l_yaw"] for a in live if a.get("theta_l_yaw") is not None]
        assert len(live) >= 10 and max(yaws) - min(yaws) > 1e-3
        r = op.post(f"/runs/{rid}/stop")
        assert r.status_code == 200 and r.json()["result"] == "stopping"
        run = wait_run(op, rid, timeout=60)
    finally:
        feed.close()
    # Every message the WebSocket sent is a LiveMessage exactly as the schema says (the
    # server built them through it; this checks what really went over the wire).
    for st in feed.states:
        assert LiveMessage.model_validate(st).model_dump(mode="json", exclude_unset=True) == st
    assert any((st.get("active") or {}).get("run_id") == rid for st in feed.states)
    assert run["status"] == "stopped", run
    assert "stopped by" in run["incomplete_reason"]
    recs = node_records(lab, rid)
    merged = TrialRecord.from_nodes(recs["leader"], recs["follower"])
    assert run["n_samples"] == len(merged) > 150
    js = op.get(f"/runs/{rid}/samples").json()
    cols = js["columns"]
    rows = np.array(js["rows"], dtype=float)
    assert rows.shape[0] == len(merged)
    step = rows[:, cols.index("step")]
    # The archive holds exactly the steps both nodes recorded. A node that stalls longer
    # than a period skips those periods (not recorded, counted in skipped_periods); only
    # then may the step column have gaps, and never more than the periods skipped.
    np.testing.assert_array_equal(step, np.asarray(merged["step"], float))
    assert np.all(np.diff(step) >= 1)
    skipped = sum(run["metrics"]["skipped_periods_by_node"].values())
    assert run["metrics"]["skipped_periods"] == skipped
    gaps = int(step[-1] - step[0] + 1 - len(step))
    assert step[0] <= skipped and gaps <= skipped, (step[0], gaps, skipped)
    if skipped == 0:
        np.testing.assert_array_equal(step, np.arange(len(merged)))
    np.testing.assert_allclose(rows[:, cols.index("theta_f_yaw")],
                               np.asarray(merged["theta_f_yaw"], float), rtol=0, atol=1e-12)
    assert "deadline_misses" in run["metrics"]
    assert op.get("/health").status_code == 200


def test_realtime_key_rotation_via_api(lab: LabServer, op: httpx.Client) -> None:
    rid = start_rt(op, duration_s=60)
    try:
        before = wait_for(lambda: (lambda ns: ns if len(ns) == 2 else None)(
            op.get("/keys").json()["nodes"]))
        assert {n["epoch"] for n in before} == {0}
        old_fp = {n["node"]: n["fingerprint"] for n in before}
        r = op.post("/keys/rotate", json={"node": "both"})
        assert r.status_code == 200, r.text
        responses: list[Any] = [r.json()]

        def rotated() -> list[dict[str, Any]] | None:
            body = op.get("/keys").json()
            responses.append(body)
            ns = body["nodes"]
            return ns if len(ns) == 2 and all(n["epoch"] == 1 for n in ns) else None

        after = wait_for(rotated, timeout=30)
        assert body_run(responses[-1]) == rid
        for n in after:
            assert n["fingerprint"] != old_fp[n["node"]]
            assert set(n) <= KEY_FIELDS, n
        history = wait_for(lambda: (lambda h: h if sum(k["epoch"] == 1 for k in h) >= 2
                                    else None)(op.get("/keys/history").json()))
        responses.append(history)
        for k in history:
            assert set(k) <= KEY_FIELDS, k
        e1 = {k["node"]: k for k in history if k["epoch"] == 1 and k["run_id"] == rid}
        assert set(e1) == {"leader", "follower"}
        e0 = [k for k in history if k["epoch"] == 0 and k["run_id"] == rid]
        assert e0 and all(k["retired"] is not None for k in e0)
        audit = op.get("/keys/rotations").json()
        responses.append(audit)
        assert any(a["action"] == "keys.rotate" and a["target"] == "both" for a in audit)
        # The trial keeps running under the new keys.
        assert op.get(f"/runs/{rid}").json()["status"] == "running"
        for body in responses:
            names = [k.lower() for k in walk_keys(body)]
            assert not [k for k in names if "secret" in k or "private" in k], names
    finally:
        op.post(f"/runs/{rid}/stop")
    run = wait_run(op, rid, timeout=60)
    assert run["status"] == "stopped"
    events = [e["kind"] for e in run["events"]]
    assert "key_switched" in events, events


def body_run(body: dict[str, Any]) -> int | None:
    return body.get("active_run")


def test_estop_and_resume_during_realtime_run(lab: LabServer, op: httpx.Client) -> None:
    token = op.headers["Authorization"].split()[1]
    feed = LiveFeed(lab, token)
    rid = start_rt(op, duration_s=60)
    try:
        feed.wait(active(rid, safety="running"))
        r = op.post("/safety/estop")
        assert r.status_code == 200 and rid in r.json()["stopped_runs"]
        s = feed.wait(active(rid, safety_l="estop", safety_f="estop"))
        assert s["active"]["safety"] == "estop"
        assert op.get("/safety").json()["safety"] == "estop"
        # New trials wait for resume.
        assert op.post("/runs", json={"scenario": "free-motion", "mode": "plain",
                                      "duration_s": 0.1}).status_code == 409
        time.sleep(0.3)  # some e-stopped steps in the record
        assert op.post("/safety/resume").status_code == 200
        feed.wait(active(rid, safety_l="running", safety_f="running"), timeout=30)
        assert op.get("/safety").json()["safety"] == "normal"
        time.sleep(0.3)
    finally:
        op.post(f"/runs/{rid}/stop")
        feed.close()
    run = wait_run(op, rid, timeout=60)
    assert run["status"] == "stopped"
    assert "estop" in [e["kind"] for e in run["events"]]
    estop_code = SafetyState.ESTOP.code
    for role, rec in node_records(lab, rid).items():
        state = np.asarray(rec["safety_state"])
        stopped = state == estop_code
        assert stopped.sum() >= 10, role
        np.testing.assert_array_equal(np.asarray(rec["i_yaw"])[stopped], 0.0)
        np.testing.assert_array_equal(np.asarray(rec["i_pitch"])[stopped], 0.0)
        last_estop = int(np.flatnonzero(stopped)[-1])
        after = state[last_estop + 1:]
        assert (after == SafetyState.RUNNING.code).sum() >= 10, role  # resumed


def _yaw_of(m: dict[str, Any]) -> float:
    w, _, _, z = m["wxyz"]
    return 2.0 * math.atan2(z, w)


def test_scene_follows_trial_drag_moves_leader_and_estop_stops(
        lab: LabServer, op: httpx.Client) -> None:
    op_token = op.headers["Authorization"].split()[1]
    viewer = lab.make_token("viewer", "rt-viewer")
    rid = start_rt(op, duration_s=60,
                   overrides={"trajectory": "interactive", "environment": "soft"})
    relay = lab.url.replace("http://", "ws://") + "/viser"
    leader_T = default_T_world_base("leader")

    def drag_frames(yaw: float, pitch: float) -> list[tuple[str, dict[str, Any]]]:
        p = [float(v) for v in forward(yaw, pitch) + leader_T[:3, 3]]
        upd = {"name": "/target", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": p, "owner": ""}
        return [("TransformControlsDragStartMessage", {"name": "/target", "owner": ""}),
                ("TransformControlsUpdateMessage", upd),
                ("TransformControlsDragEndMessage", {"name": "/target", "owner": ""})]

    async def viewer_tries() -> None:
        async with ViserWireClient(relay, {"Authorization": f"Bearer {viewer}"}) as c:
            await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            for name, fields in drag_frames(-0.8, 0.7):
                await c.send(name, **fields)
            button = await c.wait_for(lambda m: m["type"] == "GuiButtonMessage")
            await c.send("GuiUpdateMessage", uuid=button["uuid"], updates={"value": True})
            # It still watches: the leader's posture arrives through the relay (the joint
            # that moves: at rest under the refused target only gravity moves the pitch).
            await c.wait_for(lambda m: m["type"] == "SetOrientationMessage"
                             and m["name"].startswith("/arms/leader/yaw"), timeout=20)
            await asyncio.sleep(1.0)

    async def operator_drives() -> tuple[list[float], bool]:
        async with ViserWireClient(relay, {"Authorization": f"Bearer {op_token}"}) as c:
            await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            # Short of the sponge at 20° (0.349 rad): against it the pair settles at the
            # block, and only a transient would pass it.
            for name, fields in drag_frames(0.26, math.radians(45)):
                await c.send(name, **fields)
            # The leader's pose in the scene follows the trial toward the dragged yaw.
            await c.wait_for(lambda m: m["type"] == "SetOrientationMessage"
                             and m["name"] == "/arms/leader/yaw" and _yaw_of(m) > 0.2,
                             timeout=30)
            follower = await c.wait_for(lambda m: m["type"] == "SetOrientationMessage"
                                        and m["name"] == "/arms/follower/yaw"
                                        and _yaw_of(m) > 0.15, timeout=30)
            yaws = [_yaw_of(m) for m in c.seen if m["type"] == "SetOrientationMessage"
                    and m["name"] == "/arms/leader/yaw"]
            button = await c.wait_for(lambda m: m["type"] == "GuiButtonMessage")
            await c.send("GuiUpdateMessage", uuid=button["uuid"], updates={"value": True})
            return yaws, follower is not None

    try:
        wait_for(lambda: op.get(f"/runs/{rid}").json()["n_samples"] > 20)
        asyncio.run(viewer_tries())
        assert op.get("/safety").json()["safety"] == "normal"  # the viewer's click dropped
        yaws, _ = asyncio.run(operator_drives())
        # it moved there in steps (how many the paced scene sends depends on the load;
        # at rest at yaw 0 it sends none)
        assert yaws[-1] > 0.2 and len(set(yaws)) >= 2 and min(yaws) < yaws[-1]
        safety = wait_for(lambda: (lambda s: s if s == "estop" else None)(
            op.get("/safety").json()["safety"]), timeout=20)
        assert safety == "estop"
        estop = wait_for(lambda: [e for e in op.get(f"/runs/{rid}").json()["events"]
                                  if e["kind"] == "estop"], timeout=20)
        assert estop
        audit = op.get("/keys/rotations").json()  # keys audit unaffected
        assert isinstance(audit, list)
    finally:
        op.post(f"/runs/{rid}/stop")
        if op.get("/safety").json()["safety"] != "normal":
            op.post("/safety/resume")
    run = wait_run(op, rid, timeout=60)
    assert run["status"] == "stopped"
    leader = node_records(lab, rid)["leader"]
    yaw = np.asarray(leader["theta_yaw"])
    assert yaw.max() > 0.2  # the dragged target reached the trial's operator
    assert yaw.min() > -0.3  # the viewer's target did not
    state = np.asarray(leader["safety_state"])
    assert (state == SafetyState.ESTOP.code).any()  # the scene's E-STOP stopped the arm
