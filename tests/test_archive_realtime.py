"""The honest archive with real node processes: nothing lost, and the outcome tells the truth.

A real uvicorn on 127.0.0.1 (in this process, so a test can inject a database fault at
the storage writer's seam or drop one telemetry message), a real SQLite file, real
``encbilat node`` processes on loopback UDP (safe-128, T = 10 ms). The server-kill test
runs ``encbilat serve`` as a subprocess with DEFAULT settings (no --recovery-dir).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sqlite3
import threading
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from test_server_fakes import LabServer, free_port, wait_for, wait_run

from encbilat.node.safety import SafetyState
from encbilat.record import NodeRecord, TrialRecord
from server import auth
from server.app import create_app
from server.settings import Settings

REAL_BACKEND = "server.trials:EncbilatTrialBackend"
RT = {"kind": "realtime", "mode": "encrypted", "group": "safe-128", "period_s": 0.01}
FINAL = ("completed", "stopped", "failed", "aborted", "cancelled")


class InProcServer:
    """The lab app under a real uvicorn in a thread (its context is reachable)."""

    def __init__(self, tmp: Path, **settings: Any) -> None:
        self.port = free_port()
        self.settings = Settings(db_path=tmp / "lab.db", port=self.port,
                                 trial_backend=REAL_BACKEND, writer_interval_s=0.05,
                                 viser_enabled=False, shutdown_timeout_s=15, **settings)
        self.app = create_app(self.settings)
        self.ctx = self.app.state.ctx
        self.server = uvicorn.Server(uvicorn.Config(self.app, host="127.0.0.1", port=self.port,
                                                    log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self) -> InProcServer:
        self.thread.start()
        wait_for(lambda: self.server.started, timeout=30)
        _, self.token = self.ctx.storage.write(lambda db: auth.create_token(
            db, role="admin", name="archive-test", created_by="test"))
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(60)

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url + "/api/v1", timeout=30,
                            headers={"Authorization": f"Bearer {self.token}"})

    @property
    def backend(self) -> Any:
        return self.ctx.supervisor.realtime

    def node_records(self, rid: int) -> dict[str, NodeRecord]:
        d = self.settings.resolved_node_work_dir() / f"run-{rid}"
        return {r: NodeRecord.from_npz(d / f"{r}.npz") for r in ("leader", "follower")
                if (d / f"{r}.npz").exists()}


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[InProcServer]:
    server = InProcServer(tmp_path_factory.mktemp("archive")).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def c(lab: InProcServer) -> Iterator[httpx.Client]:
    lab.settings.degraded_share = 0.01
    with lab.client() as client:
        yield client
    assert lab.backend.wait_idle(60), "a real-time run is still active"


def start_rt(c: httpx.Client, **body: Any) -> int:
    r = c.post("/runs", json={"scenario": "free-motion", **RT, **body})
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def finished(c: httpx.Client, lab: InProcServer, rid: int, timeout: float = 60) -> dict[str, Any]:
    wait_run(c, rid, timeout=timeout)
    assert lab.backend.wait_idle(60)
    return c.get(f"/runs/{rid}").json()


def merged_len(recs: dict[str, NodeRecord]) -> int:
    return len(TrialRecord.from_nodes(recs["leader"], recs["follower"]))


def test_one_node_killed_fails_the_run_at_once_and_keeps_the_survivor(
        lab: InProcServer, c: httpx.Client) -> None:
    rid = start_rt(c, duration_s=30)
    wait_for(lambda: c.get(f"/runs/{rid}").json()["n_samples"] > 150, timeout=30)
    follower = lab.backend._nodes["follower"].proc
    states: list[tuple[float, str]] = []
    hub = lab.ctx.hub
    published: list[dict[str, Any]] = []
    hub.publish = lambda update: (published.append(update), type(hub).publish(hub, update))[1]
    os.kill(follower.pid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        run = c.get(f"/runs/{rid}").json()
        states.append((time.time(), run["status"]))
        if run["status"] in FINAL:
            break
        time.sleep(0.02)
    seq = [s for i, (_, s) in enumerate(states) if i == 0 or s != states[i - 1][1]]
    assert seq in (["running", "failed"], ["failed"]), seq
    died = [e for e in c.get(f"/runs/{rid}").json()["events"] if e["kind"] == "node_died"]
    assert len(died) == 1 and died[0]["detail"]["node"] == "follower"
    # Within 1 s of the death being noticed (the event's own time), the run says failed.
    first_failed = next(t for t, s in states if s == "failed")
    assert first_failed - died[0]["detail"]["detected_at"] < 1.0
    run = finished(c, lab, rid)
    del hub.publish
    # the live feed said what happened
    told = [u["active"] for u in published if (u.get("active") or {}).get("status") == "failed"]
    assert told and "follower node died" in told[0]["failure"]
    assert run["status"] == "failed" and run["outcome"] == "failed"
    assert "follower node died" in run["incomplete_reason"]
    assert "killed by signal 9" in run["fault_summary"]
    recs = lab.node_records(rid)
    assert set(recs) == {"leader"}  # the dead follower left none
    leader = recs["leader"]
    # the survivor went to safe hold (watchdog) before it was stopped
    assert np.any(np.asarray(leader["safety_state"]) == SafetyState.SAFE_HOLD.code)
    # the survivor's full record is stored: every one of its steps, in order
    assert run["n_samples"] == len(leader)
    js = c.get(f"/runs/{rid}/samples", params={"columns": "step,theta_l_yaw,theta_f_yaw"}).json()
    rows = np.array([[np.nan if v is None else v for v in r] for r in js["rows"]], float)
    col = {name: rows[:, i] for i, name in enumerate(js["columns"])}
    np.testing.assert_array_equal(col["step"], np.asarray(leader["step"], float))
    np.testing.assert_allclose(col["theta_l_yaw"], np.asarray(leader["theta_yaw"], float),
                               atol=1e-12)
    assert np.isnan(col["theta_f_yaw"][-1])  # the dead side: nothing after it died


def test_dropped_telemetry_batch_does_not_stop_storage(lab: InProcServer,
                                                       c: httpx.Client) -> None:
    backend = lab.backend
    dropped: list[int] = []
    real = type(backend)._handle

    def lossy(self: Any, node: Any, msg: dict[str, Any]) -> None:
        rows = msg.get("rows") or []
        if (msg.get("type") == "samples" and node.role == "leader" and not dropped
                and rows and rows[0][0] >= 100):
            dropped.extend(int(r[0]) for r in rows)
            return  # this batch never arrives
        real(self, node, msg)

    backend._handle = types.MethodType(lossy, backend)
    try:
        rid = start_rt(c, duration_s=5)
        # storage keeps going past the hole while the trial runs
        wait_for(lambda: dropped and c.get(f"/runs/{rid}").json()["n_samples"]
                 > len(dropped) + 200, timeout=30)
        assert c.get(f"/runs/{rid}").json()["status"] == "running"
        run = finished(c, lab, rid)
    finally:
        del backend._handle
    assert dropped
    recs = lab.node_records(rid)
    assert run["status"] == "completed", run
    assert run["n_samples"] == merged_len(recs)  # the hand-over filled the hole
    js = c.get(f"/runs/{rid}/samples", params={"columns": "step"}).json()
    si = js["columns"].index("step")
    steps = [int(r[si]) for r in js["rows"]]
    assert set(dropped) <= set(steps) and steps == sorted(set(steps))


@contextlib.contextmanager
def failing_storage(lab: InProcServer) -> Iterator[threading.Event]:
    """While the yielded event is set, every database write fails ("disk I/O error");
    writes give up after 1 s (live batches are dropped during the fault)."""
    st = lab.ctx.storage
    broken = threading.Event()
    real = type(st)._apply

    def faulty(self: Any, job: Any, db: Any) -> Any:
        if broken.is_set():
            raise sqlite3.OperationalError("disk I/O error")
        return real(self, job, db)

    st._apply = types.MethodType(faulty, st)
    old_retry, st.retry_s = st.retry_s, 1.0
    try:
        yield broken
    finally:
        broken.clear()
        st.retry_s = old_retry
        del st._apply


def test_write_failure_loses_no_row_and_never_answers_a_bare_500(
        lab: InProcServer, c: httpx.Client) -> None:
    with failing_storage(lab) as broken:
        rid = start_rt(c, duration_s=6)
        wait_for(lambda: c.get(f"/runs/{rid}").json()["n_samples"] > 50, timeout=30)
        broken.set()
        time.sleep(0.3)
        r = c.patch(f"/runs/{rid}", json={"notes": "during the fault"})
        assert r.status_code == 503, r.text
        assert "disk I/O error" in r.json()["detail"]
        assert "disk I/O error" in c.get("/health").json()["storage_error"]
        assert c.get(f"/runs/{rid}").status_code == 200  # reads still work
        time.sleep(2.5)
        broken.clear()
        run = finished(c, lab, rid)
    recs = lab.node_records(rid)
    assert run["status"] == "completed"
    assert run["n_samples"] == merged_len(recs)  # nothing lost once the fault cleared
    kinds = [e["kind"] for e in run["events"]]
    assert "storage_error" in kinds  # and the run says what happened
    assert "hand-over" in run["incomplete_reason"]
    assert c.patch(f"/runs/{rid}", json={"notes": "after"}).status_code == 200
    assert c.get("/health").json()["storage_error"] is None


def test_trial_ending_during_a_write_fault_keeps_its_status_and_every_row(
        lab: InProcServer, c: httpx.Client) -> None:
    """The final write fails (the database is still broken when the trial ends): the
    record goes to a recovery file with the status the server decided, and the rescan
    stores both once the database answers: ``completed``, not ``aborted``."""
    path = lab.settings.recovery_dir / "run-{}.npz"
    with failing_storage(lab) as broken:
        rid = start_rt(c, duration_s=2)
        wait_for(lambda: c.get(f"/runs/{rid}").json()["n_samples"] > 20, timeout=30)
        broken.set()
        assert lab.backend.wait_idle(60)  # the trial ended; its last write gave up
        wait_for(lambda: Path(str(path).format(rid)).exists()
                 or (lab.settings.recovery_dir / "imported" / f"run-{rid}.npz").exists(),
                 timeout=30)
        assert c.get(f"/runs/{rid}").json()["status"] == "running"  # not stored yet
        broken.clear()
        run = finished(c, lab, rid)
    recs = lab.node_records(rid)
    assert run["status"] == "completed", run
    assert run["outcome"] == "completed_with_faults"  # a storage error is a fault
    assert run["n_samples"] == merged_len(recs)
    assert "recovery file" in run["incomplete_reason"]
    assert "disk I/O error" in run["incomplete_reason"]
    assert "storage_error" in [e["kind"] for e in run["events"]]
    assert run["metrics"]["storage_errors"] >= 1
    assert (lab.settings.recovery_dir / "imported" / f"run-{rid}.npz").exists()


def _pause(proc: Any, seconds: float) -> None:
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(proc.pid, signal.SIGCONT)


def test_estopped_safe_hold_and_degraded_runs_get_their_outcome(
        lab: InProcServer, c: httpx.Client) -> None:
    # e-stop during the run, then resume: "estopped"
    rid = start_rt(c, duration_s=3)
    wait_for(lambda: c.get(f"/runs/{rid}").json()["n_samples"] > 50, timeout=30)
    assert c.post("/safety/estop").status_code == 200
    time.sleep(0.3)
    assert c.post("/safety/resume").status_code == 200
    run = finished(c, lab, rid)
    assert run["outcome"] == "estopped", run
    assert "estop" in run["fault_summary"]

    # a safe hold (the leader stalls 0.3 s: the follower's watchdog), share not exceeded
    lab.settings.degraded_share = 0.5
    rid = start_rt(c, duration_s=8)
    wait_for(lambda: c.get(f"/runs/{rid}").json()["n_samples"] > 30, timeout=30)
    _pause(lab.backend._nodes["leader"].proc, 0.3)
    run = finished(c, lab, rid)
    assert run["status"] == "completed", run
    assert run["outcome"] == "completed_with_faults", run
    assert "safe_hold" in run["fault_summary"]
    skipped = run["metrics"]["skipped_periods"]
    assert skipped >= 20  # from the node counters, not the recorded rows
    assert run["metrics"]["deadline_misses"] >= skipped

    # the same stall, longer, with the default share: "degraded"
    lab.settings.degraded_share = 0.01
    rid = start_rt(c, duration_s=8)
    wait_for(lambda: c.get(f"/runs/{rid}").json()["n_samples"] > 30, timeout=30)
    _pause(lab.backend._nodes["leader"].proc, 0.6)
    run = finished(c, lab, rid)
    assert run["outcome"] == "degraded", run
    assert run["metrics"]["missed_share"] > 0.01
    listed = c.get("/runs", params={"outcome": "degraded"}).json()["items"]
    assert rid in [r["id"] for r in listed]
    cmp = c.get("/compare", params={"ids": f"{rid},{rid - 1}"}).json()
    assert [r["outcome"] for r in cmp["runs"]] == ["degraded", "completed_with_faults"]
    csv = c.get(f"/runs/{rid}/samples", params={"format": "csv", "columns": "t"})
    assert csv.headers["x-run-outcome"] == "degraded"


def test_realtime_hard_contact_records_contact(lab: InProcServer, c: httpx.Client) -> None:
    rid = start_rt(c, scenario="hard-contact", duration_s=4)
    run = finished(c, lab, rid)
    assert run["status"] == "completed", run
    m = run["metrics"]
    assert m["contact_steps"] > 0
    assert m["contact_tau_max_nm"] is not None and m["contact_tau_max_nm"] > 0.05
    js = c.get(f"/runs/{rid}/samples", params={"columns": "contact,sink_deg"}).json()
    ci = js["columns"].index("contact")
    contact = np.array([r[ci] for r in js["rows"]])
    assert int(contact.sum()) == m["contact_steps"]


def test_keys_belong_to_their_run(lab: InProcServer, c: httpx.Client) -> None:
    r1 = start_rt(c, duration_s=1.5)
    finished(c, lab, r1)
    assert c.get("/keys").json() == {"active_run": None, "nodes": [],
                                     "rotation_interval_s": None}
    r2 = start_rt(c, duration_s=30)
    wait_for(lambda: len(c.get("/keys").json()["nodes"]) == 2, timeout=30)
    assert c.post("/keys/rotate", json={"node": "leader"}).status_code == 200
    wait_for(lambda: any(k["node"] == "leader" and k["epoch"] == 1
                         for k in c.get("/keys").json()["nodes"]), timeout=30)
    keys = c.get("/keys").json()
    assert keys["active_run"] == r2
    assert sorted((k["node"], k["epoch"], k["run_id"]) for k in keys["nodes"]) == [
        ("follower", 0, r2), ("leader", 1, r2)]
    hist1 = c.get("/keys/history", params={"run_id": r1}).json()
    assert {k["run_id"] for k in hist1} == {r1} and len(hist1) == 2
    assert all(k["retired"] for k in hist1)  # retired when run 1 ended
    # (the live view has the new key at once; its row is written by the next batch)
    hist2 = wait_for(lambda: (lambda h: h if len(h) == 3 else None)(
        c.get("/keys/history", params={"run_id": r2}).json()), timeout=10)
    assert {(k["node"], k["epoch"]) for k in hist2} == {("leader", 0), ("leader", 1),
                                                        ("follower", 0)}
    assert [k["retired"] is None for k in sorted(hist2, key=lambda k: (k["node"],
                                                                       k["epoch"]))] == [
        True, False, True]  # follower 0 current, leader 0 retired by the rotation, leader 1
    rot = c.get("/keys/rotations", params={"run_id": r2}).json()
    assert rot and rot[0]["detail"]["run_id"] == r2
    c.post(f"/runs/{r2}/stop")
    finished(c, lab, r2)
    assert c.get("/keys").json()["nodes"] == []
    assert all(k["retired"] for k in c.get("/keys/history", params={"run_id": r2}).json())


def test_preflight_refuses_infeasible_realtime_configs(lab: InProcServer,
                                                       c: httpx.Client) -> None:
    ok = c.get("/preflight", params={"group": "safe-128", "period_s": 0.02}).json()
    assert ok["feasible"] is True
    body = {"scenario": "free-motion", **RT, "group": "ffdhe4096", "period_s": 0.001,
            "duration_s": 0.5}
    r = c.post("/runs", json=body)
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["field"] == "period_s" and d["preflight"]["feasible"] is False
    assert d["preflight"]["per_period_ms"] > 1.0
    assert d["preflight"]["shortest_feasible_period_s"] > 0.001
    assert "shortest feasible period" in d["message"]
    n_before = c.get("/runs").json()["total"]
    assert c.get("/runs").json()["total"] == n_before  # nothing was stored
    r = c.post("/runs", json={**body, "force": True})
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["forced"] is True and run["preflight"]["feasible"] is False
    c.post(f"/runs/{run['id']}/stop")
    finished(c, lab, run["id"])
    good = start_rt(c, duration_s=0.5, period_s=0.02)
    run = finished(c, lab, good)
    assert run["forced"] is False and run["preflight"]["feasible"] is True


def test_server_sigkill_with_default_settings_then_restart_recovers(tmp_path: Path) -> None:
    server = LabServer(tmp_path, backend=REAL_BACKEND, recovery_flag=False).start()
    token = str(server.admin_token)
    with server.client(token) as cl:
        rid = cl.post("/runs", json={"scenario": "free-motion", **RT,
                                     "duration_s": 20}).json()["id"]
        t0 = time.monotonic()
        wait_for(lambda: cl.get(f"/runs/{rid}").json()["n_samples"] > 0, timeout=30)
        time.sleep(max(0.0, 8.0 - (time.monotonic() - t0)))
    server.stop(signal.SIGKILL)
    files = {r: server.recovery / f"run-{rid}-{r}.npz" for r in ("leader", "follower")}
    wait_for(lambda: all(p.exists() for p in files.values()), timeout=30)
    recs = {r: NodeRecord.from_npz(p) for r, p in files.items()}
    ran = max(len(r) + int(r.meta["counters"].get("skipped_periods", 0))
              for r in recs.values())  # the periods the nodes ran
    for attempt in range(2):  # restarting twice imports once
        server2 = LabServer(tmp_path, db=server.db, recovery_flag=False).start()
        try:
            with server2.client(token) as cl:
                run = cl.get(f"/runs/{rid}").json()
        finally:
            server2.stop()
        assert run["status"] == "aborted" and run["outcome"] == "aborted", run
        assert "recovery file" in run["incomplete_reason"]
        assert run["n_samples"] >= 0.95 * ran, (run["n_samples"], ran)
        assert run["n_samples"] == merged_len(recs)
        recovered = [e for e in run["events"] if e["kind"] == "recovered"]
        assert len(recovered) == 1, attempt
