"""Crash safety of real-time trials: SIGKILL and SIGTERM of the lab server mid-trial.

Real uvicorn subprocess, real node processes (safe-128 encrypted, T = 10 ms).
"""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
from test_server_fakes import LabServer, wait_for, wait_run

from encbilat.node.safety import SafetyState
from encbilat.record import NodeRecord, TrialRecord

REAL_BACKEND = "server.trials:EncbilatTrialBackend"
RT = {"scenario": "free-motion", "kind": "realtime", "mode": "encrypted",
      "group": "safe-128", "period_s": 0.01, "duration_s": 120}


def test_sigkill_during_realtime_trial_then_restart(tmp_path: Path) -> None:
    server = LabServer(tmp_path, backend=REAL_BACKEND).start()
    token = str(server.admin_token)
    with server.client(token) as c:
        rid = c.post("/runs", json=RT).json()["id"]
        stored = wait_for(lambda: (lambda n: n if n > 100 else None)(
            c.get(f"/runs/{rid}").json()["n_samples"]))
    server.stop(signal.SIGKILL)
    files = {r: server.recovery / f"run-{rid}-{r}.npz" for r in ("leader", "follower")}
    # The orphaned nodes see their supervisor pipe close: safe hold, then stop after
    # 0.5 s and leave their complete records as recovery files.
    wait_for(lambda: all(p.exists() for p in files.values()), timeout=30)
    recs = {r: NodeRecord.from_npz(p) for r, p in files.items()}
    for role, rec in recs.items():
        state = np.asarray(rec["safety_state"])
        assert state[-1] == SafetyState.SAFE_HOLD.code, role
        held = np.flatnonzero(state == SafetyState.SAFE_HOLD.code)
        assert held.size >= 10, role  # ≥ 0.1 s of safe hold before the node stopped
        assert np.all(state[held[0]:] == SafetyState.SAFE_HOLD.code), role  # never resumed
        assert rec.meta["stop_reason"] in ("supervisor lost", "peer stopped"), role
    assert "supervisor lost" in {rec.meta["stop_reason"] for rec in recs.values()}
    merged = TrialRecord.from_nodes(recs["leader"], recs["follower"])
    assert len(merged) > stored

    server2 = LabServer(tmp_path, db=server.db).start()
    try:
        with server2.client(token) as c:
            run = c.get(f"/runs/{rid}").json()
            assert run["status"] == "aborted", run
            assert "recovery file" in run["incomplete_reason"]
            assert run["n_samples"] >= stored
            assert run["n_samples"] == len(merged)
            js = c.get(f"/runs/{rid}/samples").json()
            rows = np.array(js["rows"], dtype=float)
            steps = rows[:, js["columns"].index("step")]
            # every merged step once, in step order (a period a node skipped has no row)
            np.testing.assert_array_equal(steps, np.asarray(merged["step"], float))
            np.testing.assert_allclose(rows[:, js["columns"].index("theta_f_yaw")],
                                       np.asarray(merged["theta_f_yaw"], float), atol=1e-12)
            # A new real-time trial is possible after the restart.
            assert c.get("/keys").json()["active_run"] is None
        imported = server.recovery / "imported"
        assert all((imported / p.name).exists() for p in files.values())
        assert not any(p.exists() for p in files.values())
    finally:
        server2.stop()


def test_sigterm_during_realtime_trial_stops_it_and_stores_the_record(tmp_path: Path) -> None:
    server = LabServer(tmp_path, backend=REAL_BACKEND).start()
    token = str(server.admin_token)
    with server.client(token) as c:
        rid = c.post("/runs", json=RT).json()["id"]
        wait_for(lambda: c.get(f"/runs/{rid}").json()["n_samples"] > 50)
    server.stop(signal.SIGTERM)
    assert any("shutting down" in ln for ln in server.lines)
    leader = NodeRecord.from_npz(tmp_path / "nodes" / f"run-{rid}" / "leader.npz")
    follower = NodeRecord.from_npz(tmp_path / "nodes" / f"run-{rid}" / "follower.npz")
    merged = TrialRecord.from_nodes(leader, follower)
    assert not list(server.recovery.glob("run-*"))  # nothing to recover: all stored
    server2 = LabServer(tmp_path, db=server.db).start()
    try:
        with server2.client(token) as c:
            run = wait_run(c, rid, timeout=10)
            assert run["status"] == "stopped", run
            assert "server shut down" in run["incomplete_reason"]
            assert run["n_samples"] == len(merged) > 50
    finally:
        server2.stop()
