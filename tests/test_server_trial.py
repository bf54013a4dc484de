"""Batch trials end to end: real lock-step trial over HTTP, the client, crash and shutdown."""

from __future__ import annotations

import signal
import threading
from pathlib import Path

import numpy as np
import pytest
from test_server_fakes import COLUMNS, LabServer, wait_for, wait_run

from encbilat.client import Lab, LabError
from server.export import csv_header


@pytest.mark.parametrize("f_model", ["true", None], ids=["f_true", "f_identified_default"])
def test_real_batch_trial_matches_direct_lock_step_run(tmp_path: Path,
                                                       f_model: str | None) -> None:
    from encbilat.trial import TrialConfig, run_trial

    server = LabServer(tmp_path, backend="server.trials:EncbilatTrialBackend").start()
    extra = {"f_model": f_model} if f_model else {}
    try:
        with Lab(server.url, str(server.admin_token)) as lab:
            run = lab.start_trial("free-motion", mode="plain", period_s=0.02, duration_s=1.0,
                                  seed=3, **extra)
            seen: list[float] = []
            run = lab.wait(run["id"], progress=seen.append, timeout=120, poll_s=0.05)
            assert run["status"] == "completed", run.get("fault_summary")
            got = lab.samples(run["id"])
            ref = run_trial(TrialConfig(scenario="free-motion", mode="plain", period_s=0.02,
                                        duration_s=1.0, seed=3, **extra))
            assert list(got) == ref.record.columns
            for col in ref.record.columns:
                want = np.asarray(ref.record[col], float)
                if "compute_ms" in col or "jitter" in col:  # wall-clock timings differ
                    assert got[col].shape == want.shape
                    continue
                np.testing.assert_array_equal(got[col], want, err_msg=col)
            assert set(run["metrics"]) == set(ref.metrics)
            with server.client(server.admin_token) as c:
                text = c.get(f"/runs/{run['id']}/samples", params={"format": "csv"}).text
                js = c.get(f"/runs/{run['id']}/samples").json()
            assert text.splitlines()[0].split(",") == csv_header(ref.record.columns)
            assert len(text.splitlines()) == len(ref.record) + 1 == len(js["rows"]) + 1
            with pytest.raises(LabError) as exc:
                lab.start_trial("free-motion", mode="encrypted", group="safe-64")
            assert exc.value.status == 422 and "overflow" in str(exc.value.detail)
            assert lab.runs(status="completed")[0]["id"] == run["id"]
    finally:
        server.stop()


def test_client_against_fake_backend(tmp_path: Path) -> None:
    server = LabServer(tmp_path).start()
    try:
        with Lab(server.url, str(server.admin_token)) as lab:
            a = lab.start_trial("free-motion", mode="plain", duration_s=1.0, tags=["s"])
            b = lab.start_trial("contact-hard", mode="plain", duration_s=0.5)
            progress: list[float] = []
            ra = lab.wait(a["id"], progress=progress.append, timeout=60, poll_s=0.02)
            rb = lab.wait(b["id"], timeout=60)
            assert ra["status"] == rb["status"] == "completed" and progress[-1] == 1.0
            s = lab.samples(a["id"], every=10, columns=["theta_l_yaw"])
            assert list(s) == ["t", "theta_l_yaw"] and s["t"].shape == (5,)
            assert lab.compare([a["id"], b["id"]])["metrics"]["steps"] == [50, 25]
            assert lab.annotate(a["id"], add_tags=["x"])["tags"] == ["s", "x"]
            with pytest.raises(LabError) as exc:
                lab.rotate_keys("both")
            assert exc.value.status == 409
            assert "Lab('http" in repr(lab) and "ebt_" not in repr(lab)
    finally:
        server.stop()


def test_kill_mid_trial_marks_aborted_and_imports_recovery_file(tmp_path: Path) -> None:
    server = LabServer(tmp_path).start()
    token = str(server.admin_token)
    with server.client(token) as c:
        rid = c.post("/runs", json={"scenario": "free-motion", "mode": "plain",
                                    "duration_s": 60, "overrides": {"sleep_s": 0.005}}
                     ).json()["id"]
        queued = c.post("/runs", json={"scenario": "free-motion", "mode": "plain"}).json()["id"]
        wait_for(lambda: c.get(f"/runs/{rid}").json()["progress"] > 0.01)
    server.stop(signal.SIGKILL)
    recovery = server.recovery / f"run-{rid}-batch.npz"
    wait_for(recovery.exists)  # the orphaned worker saw EOF, stopped, saved its record
    server2 = LabServer(tmp_path, db=server.db).start()
    try:
        assert server2.admin_token is None  # printed only on the first start
        with server2.client(token) as c:
            run = c.get(f"/runs/{rid}").json()
            assert run["status"] == "aborted" and "recovery file" in run["incomplete_reason"]
            assert run["n_samples"] > 0
            assert run["events"][-1]["kind"] == "recovered"
            rows = c.get(f"/runs/{rid}/samples").json()["rows"]
            assert len(rows) == run["n_samples"]
            assert [r[COLUMNS.index("step")] for r in rows] == list(range(len(rows)))
            q = c.get(f"/runs/{queued}").json()
            assert q["status"] == "aborted" and "server stopped" in q["incomplete_reason"]
        assert not recovery.exists() and (server.recovery / "imported" / recovery.name).exists()
    finally:
        server2.stop()


def test_sigterm_stops_running_trial_and_stores_its_record(tmp_path: Path) -> None:
    server = LabServer(tmp_path).start()
    token = str(server.admin_token)
    with server.client(token) as c:
        rid = c.post("/runs", json={"scenario": "free-motion", "mode": "plain",
                                    "duration_s": 60, "overrides": {"sleep_s": 0.005}}
                     ).json()["id"]
        queued = c.post("/runs", json={"scenario": "free-motion", "mode": "plain"}).json()["id"]
        wait_for(lambda: c.get(f"/runs/{rid}").json()["progress"] > 0.01)
    server.stop(signal.SIGTERM)
    assert any("shutting down" in ln for ln in server.lines)
    server2 = LabServer(tmp_path, db=server.db).start()
    try:
        with server2.client(token) as c:
            run = c.get(f"/runs/{rid}").json()
            assert run["status"] == "stopped", run
            assert "server shut down" in run["incomplete_reason"]
            assert run["n_samples"] > 0
            assert len(c.get(f"/runs/{rid}/samples").json()["rows"]) == run["n_samples"]
            q = c.get(f"/runs/{queued}").json()
            assert q["status"] == "cancelled" and "before the trial started" in \
                q["incomplete_reason"]
        assert not list(server.recovery.glob("run-*"))
    finally:
        server2.stop()


def test_workers_keep_api_responsive(tmp_path: Path) -> None:
    server = LabServer(tmp_path).start()
    try:
        with server.client(server.admin_token) as c:
            rid = c.post("/runs", json={"scenario": "free-motion", "mode": "plain",
                                        "duration_s": 4, "overrides": {"sleep_s": 0.01}}
                         ).json()["id"]
            wait_run(c, rid, until=("running",))
            answered = []

            def poll() -> None:
                for _ in range(20):
                    answered.append(c.get("/health").status_code)

            t = threading.Thread(target=poll)
            t.start()
            t.join(30)
            assert answered == [200] * 20
            assert c.get(f"/runs/{rid}").json()["status"] == "running"
            assert wait_run(c, rid)["status"] == "completed"
    finally:
        server.stop()
