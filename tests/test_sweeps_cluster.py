"""Batch trials on a real Dask ``LocalCluster`` (2 worker processes on loopback).

The server runs in its own process (``batch_cluster`` = the cluster's scheduler); the
workers import encbilat from this install, run the trials and return the records; the
server alone writes SQLite.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from distributed import Client, LocalCluster
from test_server_fakes import ROOT, TESTS, LabServer, wait_for

from encbilat.client import Lab

REAL = "server.trials:EncbilatTrialBackend"
# wall-clock measurements differ between any two runs of the same trial
TIMING = ("compute_ms", "realtime_factor", "deadline_misses", "jitter")


@pytest.fixture(scope="module")
def cluster() -> Iterator[LocalCluster]:
    old = os.environ.get("PYTHONPATH")
    # the fake backend lives in tests/: the spawned workers must import it too
    os.environ["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(ROOT)] + ([old] if old else []))
    try:
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          host="127.0.0.1", scheduler_port=0, dashboard_address=":0",
                          silence_logs=40) as c:
            yield c
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


def _server(tmp: Path, name: str, backend: str, cluster: LocalCluster | None,
            **env: str) -> LabServer:
    d = tmp / name
    d.mkdir()
    if cluster is not None:
        env["ENCBILAT_BATCH_CLUSTER"] = cluster.scheduler_address
    return LabServer(d, backend=backend, env=env).start()


def _stored(db: Path, sweep_id: int) -> list[tuple[int, int, int]]:
    with sqlite3.connect(db) as con:
        return con.execute("SELECT sweep_index, id, n_samples FROM runs WHERE sweep_id = ? "
                           "ORDER BY sweep_index", [sweep_id]).fetchall()


def _steps(db: Path, run_id: int) -> int:
    with sqlite3.connect(db) as con:
        return int(con.execute("SELECT coalesce(sum(n), 0) FROM sample_chunks WHERE "
                               "run_id = ?", [run_id]).fetchone()[0])


def _untimed(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if not any(t in k for t in TIMING)}


def test_cluster_sweep_matches_the_local_pool(tmp_path: Path, cluster: LocalCluster) -> None:
    # plain mode: bit-identical across runs (encrypted trials differ in the last bits,
    # from their fresh random keys, wherever they run)
    base = {"scenario": "free-motion", "mode": "plain", "duration_s": 0.6, "f_model": "true"}
    grid = {"period_s": [0.02, 0.01], "seed": [1, 2, 3]}
    on_cluster = _server(tmp_path, "cluster", REAL, cluster)
    local = _server(tmp_path, "local", REAL, None)
    try:
        with Lab(on_cluster.url, str(on_cluster.admin_token)) as lab:
            st = lab.status()
            sw = lab.sweep(base, grid, name="cluster")
            assert sw["n_points"] == 6
            done = lab.wait_sweep(sw["id"], timeout=240, poll_s=0.2)
            assert lab.status()["executor"]["kind"] == "dask", st
        with Lab(local.url, str(local.admin_token)) as lab:
            ref = lab.wait_sweep(lab.sweep(base, grid)["id"], timeout=240, poll_s=0.2)
            assert lab.status()["executor"] == {"kind": "local", "workers": 1}
            ref_events = {p["index"]: lab.run(p["run_id"])["events"] for p in ref["points"]}
        assert done["status"] == ref["status"] == "completed"
        assert done["counts"] == {"completed": 6}
        workers_used = set()
        with Lab(on_cluster.url, str(on_cluster.admin_token)) as lab:
            for p, q in zip(done["points"], ref["points"], strict=True):
                assert p["point"] == q["point"]
                run = lab.run(p["run_id"])
                steps = round(0.6 / p["point"]["period_s"])
                assert run["metrics"]["steps"] == steps
                assert _untimed(run["metrics"]) == _untimed(lab_metrics(local, q["run_id"]))
                assert _untimed(p["metrics"]) == _untimed(q["metrics"])
                cl = [e for e in run["events"] if e["kind"] == "cluster"]
                assert len(cl) == 1 and cl[0]["detail"]["retried"] is False
                workers_used.add(cl[0]["detail"]["worker"])
                assert not [e for e in ref_events[q["index"]] if e["kind"] == "cluster"]
                # samples identical too (timing columns aside)
                got = lab.samples(p["run_id"], columns=["theta_f_yaw", "tau_l_pitch", "step"])
                with Lab(local.url, str(local.admin_token)) as lab2:
                    want = lab2.samples(q["run_id"],
                                        columns=["theta_f_yaw", "tau_l_pitch", "step"])
                for c in want:
                    np.testing.assert_array_equal(got[c], want[c], err_msg=c)
        assert workers_used <= set(cluster.scheduler_info["workers"])
        assert len(workers_used) == 2  # both worker processes took trials
        rows = _stored(on_cluster.db, done["id"])
        assert [r[0] for r in rows] == list(range(6))  # every point stored once
        for _, rid, n in rows:
            assert n == _steps(on_cluster.db, rid) > 0  # samples written once
    finally:
        on_cluster.stop()
        local.stop()


def lab_metrics(server: LabServer, run_id: int) -> dict[str, Any]:
    with Lab(server.url, str(server.admin_token)) as lab:
        return lab.run(run_id)["metrics"]


def _task_worker(client: Client, run_id: int) -> str | None:
    key = f"encbilat-run-{run_id}"
    for addr, keys in client.processing().items():
        if key in keys:
            return addr
    return None


def test_killed_worker_task_is_retried_elsewhere_without_duplicates(
        tmp_path: Path, cluster: LocalCluster) -> None:
    server = _server(tmp_path, "kill", "test_server_fakes:FakeTrialBackend", cluster)
    # 150 steps of >= 30 ms: the kill lands seconds before the first point would end
    base = {"scenario": "free-motion", "mode": "plain", "duration_s": 3.0,
            "overrides": {"sleep_s": 0.03}}
    try:
        with Lab(server.url, str(server.admin_token)) as lab, \
                Client(cluster.scheduler_address, set_as_default=False) as client:
            sw = lab.sweep(base, {"seed": [1, 2, 3, 4]})
            first = sw["points"][0]["run_id"]
            wait_for(lambda: (lab.run(first)["progress"] or 0) > 0.1, timeout=60)
            victim = wait_for(lambda: _task_worker(client, first), timeout=30)
            assert (lab.run(first)["progress"] or 0) < 0.8
            pids = client.run(os.getpid)
            os.kill(pids[victim], signal.SIGKILL)
            t_kill = time.monotonic()
            done = lab.wait_sweep(sw["id"], timeout=180, poll_s=0.2)
            assert time.monotonic() - t_kill < 180
            assert done["status"] == "completed" and done["counts"] == {"completed": 4}
            run = lab.run(first)
            cl = [e for e in run["events"] if e["kind"] == "cluster"]
            assert len(cl) == 1
            assert cl[0]["detail"]["retried"] is True
            assert victim in cl[0]["detail"]["workers_seen"]
            assert cl[0]["detail"]["worker"] != victim
            for p in done["points"]:
                s = lab.samples(p["run_id"], columns=["step"])
                assert s["step"].tolist() == list(range(150))  # one complete record
        rows = _stored(server.db, done["id"])
        assert [r[0] for r in rows] == [0, 1, 2, 3]  # no lost points, none twice
        with sqlite3.connect(server.db) as con:
            assert con.execute("SELECT count(*) FROM runs").fetchone()[0] == 4
    finally:
        server.stop()


def test_cancel_a_cluster_sweep_and_stop_a_running_task(tmp_path: Path,
                                                        cluster: LocalCluster) -> None:
    server = _server(tmp_path, "cancel", "test_server_fakes:FakeTrialBackend", cluster)
    base = {"scenario": "free-motion", "mode": "plain", "duration_s": 30.0,
            "overrides": {"sleep_s": 0.01}}
    try:
        with Lab(server.url, str(server.admin_token)) as lab:
            sw = lab.sweep(base, {"seed": [1, 2, 3, 4, 5, 6]})
            wait_for(lambda: lab.sweep_status(sw["id"])["counts"].get("running") == 2)
            wait_for(lambda: all((p["progress"] or 0) > 0.01 for p in
                                 lab.sweep_status(sw["id"])["points"][:2]))
            res = lab.cancel_sweep(sw["id"], stop_running=True)
            assert len(res["cancelled_runs"]) == 4 and len(res["stopping_runs"]) == 2
            done = lab.wait_sweep(sw["id"], timeout=60, poll_s=0.2)
            assert done["status"] == "cancelled"
            assert sorted(p["status"] for p in done["points"]) == ["cancelled"] * 4 + [
                "stopped"] * 2
            for p in done["points"][:2]:  # stopped on the worker, partial record kept
                run = lab.run(p["run_id"])
                assert 0 < run["n_samples"] < 3000
                assert "stopped by" in run["incomplete_reason"]
    finally:
        server.stop()


def test_unreachable_cluster_fails_the_run_with_the_reason(tmp_path: Path) -> None:
    from test_server_fakes import free_port

    server = _server(tmp_path, "nowhere", "test_server_fakes:FakeTrialBackend", None,
                     ENCBILAT_BATCH_CLUSTER=f"tcp://127.0.0.1:{free_port()}",
                     ENCBILAT_BATCH_CLUSTER_CONNECT_TIMEOUT_S="1")
    try:
        with Lab(server.url, str(server.admin_token)) as lab:
            run = lab.wait(lab.start_trial("free-motion", mode="plain")["id"], timeout=60)
            assert run["status"] == "failed"
            assert "cannot reach the Dask scheduler" in run["fault_summary"]
            assert "batch_cluster" in run["fault_summary"]
    finally:
        server.stop()


def _set_version(v: str) -> str:
    import encbilat

    old, encbilat.__version__ = encbilat.__version__, v
    return old


def test_worker_with_another_encbilat_version_is_refused(tmp_path: Path,
                                                         cluster: LocalCluster) -> None:
    server = _server(tmp_path, "version", "test_server_fakes:FakeTrialBackend", cluster)
    try:
        with Client(cluster.scheduler_address, set_as_default=False) as client:
            olds = client.run(_set_version, "0.0.0-other")
            try:
                with Lab(server.url, str(server.admin_token)) as lab:
                    run = lab.wait(lab.start_trial("free-motion", mode="plain")["id"],
                                   timeout=60)
            finally:
                for old in set(olds.values()):
                    client.run(_set_version, old)
        assert run["status"] == "failed" and run["n_samples"] == 0
        assert "runs encbilat 0.0.0-other" in run["fault_summary"]
        assert "same pinned version" in run["fault_summary"]
    finally:
        server.stop()
