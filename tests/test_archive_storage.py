"""The honest archive, unit level: retried writes, step-keyed merges, outcomes, keys, settings.

Real SQLite files; a database fault is injected at the writer's one seam
(``Storage._apply``) as the ``sqlite3.OperationalError`` a read-only or failing disk gives.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from encbilat.record import SCENE_COLUMNS, NodeRecord, TrialRecord
from server import crud
from server.settings import Settings
from server.storage import Storage, StorageUnavailable


class FaultyStorage(Storage):
    """A storage whose database 'fails' (disk I/O error) while ``broken`` is set."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.broken = threading.Event()

    def _apply(self, job: Any, db: Any) -> Any:
        if self.broken.is_set():
            raise sqlite3.OperationalError("disk I/O error")
        return super()._apply(job, db)


def _run(st: Storage, **kw: Any) -> int:
    args = dict(kind="realtime", scenario="free-motion", mode="encrypted", group="safe-128",
                period_s=0.01, duration_s=1.0, config={}, operator="t")
    args.update(kw)
    return st.write(lambda db: crud.create_run(db, **args))


def rows(steps: list[int], ncols: int = 3) -> tuple[list[str], np.ndarray]:
    cols = ["step", "t", "x"][:ncols]
    data = np.array([[s, s * 0.01, s * 10.0] for s in steps], dtype=float)
    return cols, data


def test_durable_write_survives_a_fault_and_api_write_gets_503(tmp_path: Path) -> None:
    with FaultyStorage(tmp_path / "a.db", batch_interval_s=0.01, retry_s=30) as st:
        rid = _run(st)
        st.broken.set()
        cols, data = rows(list(range(100)))
        fut = st.submit(lambda db: crud.merge_samples(db, rid, cols, data), urgent=False)
        t0 = time.monotonic()
        with pytest.raises(StorageUnavailable, match="disk I/O error"):
            st.write(lambda db: crud.update_run(db, rid, notes="x"))
        assert time.monotonic() - t0 < 5  # an answer (503), not a hang
        assert st.error is not None and "disk I/O error" in st.error
        time.sleep(0.3)
        assert not fut.done()  # kept, being retried
        st.broken.clear()
        assert fut.result(timeout=10) == 100
        assert st.error is None
        with st.reader() as db:
            assert crud.get_run(db, rid)["n_samples"] == 100


def test_durable_write_gives_up_after_retry_window(tmp_path: Path) -> None:
    with FaultyStorage(tmp_path / "a.db", batch_interval_s=0.01, retry_s=0.5) as st:
        rid = _run(st)
        st.broken.set()
        cols, data = rows([0, 1, 2])
        fut = st.submit(lambda db: crud.merge_samples(db, rid, cols, data), urgent=False)
        with pytest.raises(StorageUnavailable, match="retried"):
            fut.result(timeout=10)
        st.broken.clear()
        with st.reader() as db:  # the counter never passes unwritten rows
            assert crud.get_run(db, rid)["n_samples"] == 0
            assert crud.sample_step_count(db, rid) == 0


def test_merge_is_idempotent_and_fills_gaps_in_step_order(tmp_path: Path) -> None:
    with Storage(tmp_path / "a.db") as st:
        rid = _run(st)
        cols, data = rows(list(range(0, 10)) + list(range(15, 30)))  # 10..14 missing
        assert st.write(lambda db: crud.merge_samples(db, rid, cols, data)) == 25
        assert st.write(lambda db: crud.merge_samples(db, rid, cols, data)) == 0  # again: none
        _, full = rows(list(range(0, 40)))
        assert st.write(lambda db: crud.merge_samples(db, rid, cols, full)) == 15
        assert st.write(lambda db: crud.merge_samples(db, rid, cols, full)) == 0
        with st.reader() as db:
            _, got = crud.read_samples(db, rid)
            assert crud.get_run(db, rid)["n_samples"] == 40
            np.testing.assert_array_equal(got[:, 0], np.arange(40))
            np.testing.assert_array_equal(got, full)
            np.testing.assert_array_equal(crud.stored_steps(db, rid), np.arange(40))
            np.testing.assert_array_equal(crud.stored_steps(db, rid, 12, 17), np.arange(12, 18))


def test_live_batches_with_gaps_and_late_fills_store_each_step_once(tmp_path: Path) -> None:
    """Small live batches (as a real-time trial merges them), out-of-order late batches
    and windows that start inside a chunk: the windowed look-up of stored steps (which
    reads only the chunks that can overlap) agrees with the whole-run one."""
    rng = np.random.default_rng(7)
    steps = np.arange(600)
    order = [steps[i:i + int(rng.integers(1, 5))] for i in range(0, 600, 4)]
    late = [b for n, b in enumerate(order) if n % 7 == 3]  # dropped now, re-sent later
    with Storage(tmp_path / "live.db") as st:
        rid = _run(st)
        for n, b in enumerate(order):
            if n % 7 != 3:
                cols, data = rows(b.tolist())
                assert st.write(lambda db, c=cols, d=data: crud.merge_samples(db, rid, c, d)) \
                    == len(b)
        with st.reader() as db:
            have = crud.stored_steps(db, rid)
            for lo in (0, 1, 2, 13, 250, 597):
                for hi in (lo, lo + 1, lo + 9, 700):
                    want = have[(have >= lo) & (have <= hi)]
                    np.testing.assert_array_equal(crud.stored_steps(db, rid, lo, hi), want)
            assert not np.isin(np.concatenate(late), have).any()
        # a hand-over of the whole record fills exactly the steps not stored yet
        cols, full = rows(steps.tolist())
        added = st.write(lambda db: crud.merge_samples(db, rid, cols, full))
        assert added == 600 - have.size
        assert st.write(lambda db: crud.merge_samples(db, rid, cols, full)) == 0
        with st.reader() as db:
            _, got = crud.read_samples(db, rid)
            np.testing.assert_array_equal(got, full)
            assert crud.get_run(db, rid)["n_samples"] == 600
            assert crud.sample_step_count(db, rid) == 600
            n_chunks = db.execute("SELECT count(*) FROM sample_chunks WHERE run_id = ?",
                                  [rid]).fetchone()[0]
        # the run's end joins the tiny live chunks; rows, order and windows are unchanged
        removed = st.write(lambda db: crud.compact_samples(db, rid, chunk_rows=100))
        assert removed > 0
        with st.reader() as db:
            meta = db.execute("SELECT step0, n, t0, t1 FROM sample_chunks WHERE run_id = ? "
                              "ORDER BY step0", [rid]).fetchall()
            assert len(meta) == n_chunks - removed and max(n for _, n, *_ in meta) <= 100
            assert [a for a, *_ in meta] == sorted({a for a, *_ in meta})
            _, again = crud.read_samples(db, rid)
            np.testing.assert_array_equal(again, full)
            _, window = crud.read_samples(db, rid, t0=1.234, t1=3.5)
            np.testing.assert_array_equal(window, full[(full[:, 1] >= 1.234) & (full[:, 1] <= 3.5)])
            np.testing.assert_array_equal(crud.stored_steps(db, rid, 95, 305), np.arange(95, 306))
        assert st.write(lambda db: crud.compact_samples(db, rid, chunk_rows=100)) == 0


@pytest.mark.parametrize(("status", "kinds", "metrics", "want"), [
    ("completed", [], {"missed_share": 0.0}, "completed"),
    ("completed", ["safe_hold"], {"missed_share": 0.0}, "completed_with_faults"),
    ("completed", [], {"safety": {"safe_hold_steps": 3}}, "completed_with_faults"),
    ("completed", ["safe_hold"], {"missed_share": 0.2}, "degraded"),
    ("completed", [], {"missed_share": 0.011}, "degraded"),
    ("completed", [], {"missed_share": 0.009}, "completed"),
    ("completed", ["estop", "resume"], {}, "estopped"),
    ("stopped", ["estop"], {}, "estopped"),
    ("stopped", [], {"missed_share": 0.5}, "stopped"),
    ("failed", ["estop"], {}, "failed"),
    ("aborted", [], {}, "aborted"),
    ("cancelled", [], {}, None),
    ("running", [], {}, None),
])
def test_outcome_of(status: str, kinds: list[str], metrics: dict[str, Any],
                    want: str | None) -> None:
    events = [{"kind": k} for k in kinds]
    assert crud.outcome_of(status, events, metrics, degraded_share=0.01) == want


def test_final_status_sets_outcome_fault_summary_duration_and_retires_keys(
        tmp_path: Path) -> None:
    with Storage(tmp_path / "a.db") as st:
        r1 = _run(st, duration_s=None, config={"degraded_share": 0.01})
        r2 = _run(st)
        plain = _run(st, mode="plain", group="ffdhe2048")

        def keys(db: Any) -> None:
            for rid in (r1, r2):
                for node in ("leader", "follower"):
                    crud.record_key(db, node=node, epoch=0, group="safe-128",
                                    fingerprint=f"{rid}{node}0", run_id=rid)
            # a rotation in run 2 retires run 2's epoch 0 only
            crud.record_key(db, node="leader", epoch=1, group="safe-128",
                            fingerprint="r2l1", run_id=r2)
        st.write(keys)
        with st.reader() as db:
            cur = crud.list_keys(db, current_only=True)
            assert {(k["run_id"], k["node"], k["epoch"]) for k in cur} == {
                (r1, "leader", 0), (r1, "follower", 0), (r2, "leader", 1), (r2, "follower", 0)}
            assert crud.get_run(db, plain)["group"] is None  # plain runs have no group
        cols, data = rows(list(range(250)))
        st.write(lambda db: crud.merge_samples(db, r1, cols, data))
        st.write(lambda db: (crud.add_events(db, r1, [
            {"kind": "safe_hold", "step": 40, "detail": "peer silent for more than 10 periods"}]),
            crud.update_run(db, r1, status="completed", metrics={"missed_share": 0.0})))
        with st.reader() as db:
            run = crud.get_run(db, r1)
            assert run["outcome"] == "completed_with_faults"
            assert "safe_hold at step 40: peer silent" in run["fault_summary"]
            assert run["duration_s"] == pytest.approx(2.5)  # its real duration
            assert crud.list_keys(db, current_only=True, run_id=r1) == []
            assert len(crud.list_keys(db, current_only=True, run_id=r2)) == 2
            assert {k["run_id"] for k in crud.list_keys(db, run_id=r1)} == {r1}


def test_recovery_dir_is_absolute_in_one_place(tmp_path: Path) -> None:
    s = Settings(db_path=tmp_path / "sub" / "lab.db")
    assert s.recovery_dir == (tmp_path / "sub" / "recovery").resolve()
    assert s.recovery_dir.is_absolute()
    assert Settings(recovery_dir=tmp_path / "r").recovery_dir == tmp_path / "r"


def test_contact_columns_are_one_definition_for_batch_and_realtime() -> None:
    from encbilat.trial import TrialConfig, run_trial
    from encbilat.trial.runner import build_scene

    cfg = TrialConfig(scenario="hard-contact", mode="plain", duration_s=9.0, f_model="true")
    res = run_trial(cfg)
    batch = res.record
    # The real-time path: the nodes' records merged with the scenario's block.
    block = build_scene(cfg.resolved_scenario(), seed=0).block
    nodes = res.nodes
    rt = TrialRecord.from_nodes(nodes["leader"], nodes["follower"], block=block,
                                block_axis="yaw")
    assert rt.columns == batch.columns
    assert set(SCENE_COLUMNS) <= set(rt.columns)
    np.testing.assert_array_equal(rt["contact"], batch["contact"])
    np.testing.assert_allclose(rt["sink_deg"], batch["sink_deg"], atol=1e-12)
    assert int(np.sum(rt["contact"])) > 0
    free = TrialRecord.from_nodes(NodeRecord("leader", {"step": [0, 1], "t": [0, .01]}),
                                  NodeRecord("follower", {"step": [0, 1], "t": [0, .01]}))
    assert free.columns == batch.columns and int(np.sum(free["contact"])) == 0


def test_preflight_times_the_real_crypto_and_judges_by_orders_of_magnitude() -> None:
    from server.preflight import clear_cache, estimate

    clear_cache()
    slow = estimate(mode="encrypted", group="ffdhe4096", period_s=0.001)
    assert not slow["feasible"] and not slow["cached"]
    assert slow["per_period_ms"] > slow["period_ms"]
    assert slow["shortest_feasible_period_s"] > 0.001
    again = estimate(mode="encrypted", group="ffdhe4096", period_s=0.5)
    assert again["cached"] and again["per_period_ms"] == slow["per_period_ms"]
    assert again["feasible"]  # the same cost fits a long period
    ok = estimate(mode="encrypted", group="safe-128", period_s=0.02)
    assert ok["feasible"] and ok["per_period_ms"] < ok["period_ms"]
    plain = estimate(mode="plain", group=None, period_s=0.01)
    assert plain["feasible"] and plain["group"] is None


def test_node_recovery_files_import_once_and_a_lone_fresh_side_waits(tmp_path: Path) -> None:
    import os

    from server.nodes import merge_node_recovery
    from server.recovery import import_recovery_files

    rec_dir = tmp_path / "recovery"
    rec_dir.mkdir()
    n = 120
    data = {"step": np.arange(n), "t": np.arange(n) * 0.01, "theta_yaw": np.linspace(0, 1, n)}
    for role in ("leader", "follower"):
        NodeRecord(role, data, {"counters": {"skipped_periods": 0}}).to_npz(
            rec_dir / f"run-1-{role}.npz")
    lone = rec_dir / "run-2-leader.npz"
    NodeRecord("leader", data).to_npz(lone)
    (rec_dir / "run-2-follower.npz.tmp.npz").write_bytes(b"being written")
    with Storage(tmp_path / "a.db") as st:
        r1, r2 = _run(st, status="running"), _run(st, status="running")
        assert (r1, r2) == (1, 2)
        st.write(lambda db: crud.update_run(db, r1, status="running"))
        merged = merge_node_recovery(rec_dir)
        assert [p.name for p in merged] == ["run-1.npz"]  # run 2's lone side is fresh: waits
        reports = import_recovery_files(st, rec_dir)
        assert [(r.run_id, r.rows_added) for r in reports] == [(1, n)]
        assert (rec_dir / "run-2-follower.npz.tmp.npz").exists()  # a temp file is left alone
        old = time.time() - 60
        os.utime(lone, (old, old))
        assert [p.name for p in merge_node_recovery(rec_dir, skip={2})] == []
        assert [p.name for p in merge_node_recovery(rec_dir)] == ["run-2.npz"]
        # the same rows again (a copy of the file): nothing added
        NodeRecord("leader", data).to_npz(rec_dir / "run-1-leader.npz")
        NodeRecord("follower", data).to_npz(rec_dir / "run-1-follower.npz")
        old2 = time.time() - 60
        for p in rec_dir.glob("run-1-*.npz"):
            os.utime(p, (old2, old2))
        merge_node_recovery(rec_dir)
        again = {r.run_id: r.rows_added for r in import_recovery_files(st, rec_dir)}
        assert again == {1: 0, 2: n}
        with st.reader() as db:
            for rid in (r1, r2):
                run = crud.get_run(db, rid)
                assert run["n_samples"] == n and run["status"] == "aborted"
                assert run["outcome"] == "aborted"
