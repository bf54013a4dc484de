"""Storage engine, sample chunks and the recovery importer."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import sqlite_utils

from server import crud
from server.recovery import import_recovery_files, read_recovery_file, write_recovery_npz
from server.storage import Storage, StorageClosedError, decode_chunk, encode_chunk

COLS = ["t", "a", "b"]


@pytest.fixture
def st(tmp_path: Path):
    s = Storage(tmp_path / "t.db", batch_interval_s=0.05).open()
    yield s
    s.close()


def new_run(st: Storage, **kw) -> int:
    args = {"kind": "batch", "scenario": "free-motion", "mode": "plain", "group": "ffdhe2048",
            "period_s": 0.02, "duration_s": 1.0, "config": {}, "operator": "test", **kw}
    return st.write(lambda db: crud.create_run(db, **args))


def rows(n: int, start: int = 0) -> np.ndarray:
    k = np.arange(start, start + n, dtype=float)
    return np.column_stack([k * 0.02, np.sin(k), np.where(k % 7 == 0, np.nan, k)])


def test_chunk_codec_roundtrip() -> None:
    a = rows(10)
    np.testing.assert_array_equal(decode_chunk(encode_chunk(a), 3), a)
    with pytest.raises(ValueError, match="does not split into 4 columns"):
        decode_chunk(encode_chunk(a), 4)


def test_non_urgent_writes_are_batched(st: Storage) -> None:
    rid = new_run(st)
    before = st.batches_committed
    futs = [st.submit(lambda db, i=i: crud.add_events(db, rid, [{"step": i, "kind": "x"}]),
                      urgent=False) for i in range(200)]
    for f in futs:
        f.result(10)
    assert st.batches_committed - before < 20  # 200 writes in a few ~50 ms batches
    with st.reader() as db:
        assert len(crud.list_events(db, rid)) == 200


def test_failing_write_does_not_roll_back_neighbours(st: Storage) -> None:
    rid = new_run(st)
    ok1 = st.submit(lambda db: crud.add_events(db, rid, [{"kind": "a"}]), urgent=False)

    def bad(db: sqlite_utils.Database) -> None:
        crud.add_events(db, rid, [{"kind": "lost"}])
        raise ValueError("bad write")

    f_bad = st.submit(bad, urgent=False)
    ok2 = st.submit(lambda db: crud.add_events(db, rid, [{"kind": "b"}]))
    ok1.result(5), ok2.result(5)
    with pytest.raises(ValueError, match="bad write"):
        f_bad.result(5)
    with st.reader() as db:
        assert [e["kind"] for e in crud.list_events(db, rid)] == ["a", "b"]


def test_readers_use_own_read_only_connections(st: Storage) -> None:
    rid = new_run(st)
    with st.reader() as db:
        assert crud.get_run(db, rid)["status"] == "queued"
        with pytest.raises(Exception, match=r"readonly|query_only|attempt to write"):
            db.execute("DELETE FROM runs")
    results = []

    def read() -> None:
        with st.reader() as db:
            results.append(crud.get_run(db, rid)["id"])

    threads = [threading.Thread(target=read) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [rid] * 8


def test_write_after_close_raises(tmp_path: Path) -> None:
    s = Storage(tmp_path / "c.db").open()
    s.close()
    with pytest.raises(StorageClosedError, match=r"call Storage\.open"):
        s.submit(lambda db: None)


def test_samples_append_window_and_columns(st: Storage) -> None:
    rid = new_run(st)
    a, b = rows(1234), rows(766, start=1234)
    st.write(lambda db: crud.append_samples(db, rid, COLS, a))
    st.write(lambda db: crud.append_samples(db, rid, COLS, b))
    with st.reader() as db:
        cols, got = crud.read_samples(db, rid)
        assert cols == COLS
        np.testing.assert_array_equal(got, np.concatenate([a, b]))
        assert crud.get_run(db, rid)["n_samples"] == 2000
        _, win = crud.read_samples(db, rid, t0=10.0, t1=12.0)
        assert win[0, 0] == pytest.approx(10.0) and win[-1, 0] == pytest.approx(12.0)
        assert win.shape[0] == 101
    with pytest.raises(ValueError, match="cannot append"):
        st.write(lambda db: crud.append_samples(db, rid, ["t", "x", "y"], rows(3)))
    with pytest.raises(ValueError, match="shape"):
        st.write(lambda db: crud.append_samples(db, rid, COLS, np.zeros((3, 2))))


def test_list_runs_filters(st: Storage) -> None:
    r1 = new_run(st, tags=["sweep", "a"], notes="first GOOD run")
    r2 = new_run(st, mode="encrypted", group="safe-128", tags=["sweep"])
    new_run(st, scenario="contact-hard")
    with st.reader() as db:
        assert [r["id"] for r in crud.list_runs(db, tag="sweep")[0]] == [r2, r1]
        assert [r["id"] for r in crud.list_runs(db, group="safe-128")[0]] == [r2]
        assert [r["id"] for r in crud.list_runs(db, text="good")[0]] == [r1]
        items, total = crud.list_runs(db, limit=1, offset=1)
        assert total == 3 and len(items) == 1 and items[0]["id"] == r2


def test_recovery_import_csv_and_npz(st: Storage, tmp_path: Path) -> None:
    rec = tmp_path / "recovery"
    rec.mkdir()
    r_csv, r_npz, r_rec = new_run(st), new_run(st), new_run(st)
    st.write(lambda db: crud.update_run(db, r_csv, status="running"))
    st.write(lambda db: crud.update_run(db, r_npz, status="running"))
    data = rows(40)
    # 10 rows were stored before the "crash"; the file has all 40
    st.write(lambda db: crud.append_samples(db, r_csv, COLS, data[:10]))
    lines = [",".join(COLS)] + [",".join("nan" if np.isnan(v) else repr(float(v)) for v in row)
                                for row in data] + ["0.9,1.0"]  # truncated last line
    (rec / f"run-{r_csv}-leader.csv").write_text("\n".join(lines) + "\n")
    write_recovery_npz(rec / f"run-{r_npz}-batch.npz", COLS, data, events=[
        {"step": 3, "kind": "fault", "detail": {"x": 1}}])
    # the encbilat.record NPZ layout: one array per column + __meta__
    np.savez(rec / f"run-{r_rec}.npz", __meta__=np.array("{}"),
             **{c: data[:, i] for i, c in enumerate(COLS)})
    (rec / "unrelated.txt").write_text("x")
    reports = import_recovery_files(st, rec)
    assert sorted((r.run_id, r.rows_in_file, r.rows_added, r.error) for r in reports) == sorted(
        [(r_csv, 40, 30, None), (r_npz, 40, 40, None), (r_rec, 40, 40, None)])
    with st.reader() as db:
        for rid in (r_csv, r_npz, r_rec):
            _, got = crud.read_samples(db, rid)
            np.testing.assert_array_equal(got, data)
        assert crud.get_run(db, r_csv)["status"] == "aborted"
        assert "recovery file" in crud.get_run(db, r_csv)["incomplete_reason"]
        assert [e["kind"] for e in crud.list_events(db, r_npz)] == ["fault", "recovered"]
    assert not list(rec.glob("run-*"))  # moved to imported/
    assert len(list((rec / "imported").glob("run-*"))) == 3
    assert import_recovery_files(st, rec) == []


def test_recovery_bad_file_is_reported(st: Storage, tmp_path: Path) -> None:
    rec = tmp_path / "r"
    rec.mkdir()
    (rec / "run-99.csv").write_text("a,b\n1,2\n")
    (rec / "run-98.csv").write_text("t,a\n1\n")
    reports = {r.run_id: r.error for r in import_recovery_files(st, rec)}
    assert "no 't' column" in reports[99]
    assert "expected 2 values" in reports[98]
    with pytest.raises(ValueError, match=r"csv or \.npz"):
        read_recovery_file(tmp_path / "run-1.txt")


def test_recovery_file_with_a_final_status_ends_the_run_as_decided(st: Storage,
                                                                    tmp_path: Path) -> None:
    rec = tmp_path / "r"
    rec.mkdir()
    good, bad = new_run(st), new_run(st)
    for rid in (good, bad):
        st.write(lambda db, rid=rid: crud.update_run(db, rid, status="running"))
    data = rows(30)
    st.write(lambda db: crud.append_samples(db, good, COLS, data[:10]))
    write_recovery_npz(rec / f"run-{good}.npz", COLS, data, {"missed_share": 0.0},
                       [{"kind": "storage_error", "detail": {"reason": "disk I/O error"}}],
                       final={"status": "completed", "incomplete_reason": "kept in a file"})
    write_recovery_npz(rec / f"run-{bad}.npz", COLS, data, final={"status": "running"})
    reports = {r.run_id: r for r in import_recovery_files(st, rec)}
    assert reports[good].rows_added == 20 and reports[good].error is None
    assert "final status" in reports[bad].error  # refused; the file stays for a look
    assert (rec / f"run-{bad}.npz").exists()
    with st.reader() as db:
        run = crud.get_run(db, good)
        assert run["status"] == "completed" and run["incomplete_reason"] == "kept in a file"
        assert run["outcome"] == "completed_with_faults"  # its storage_error event
        assert run["metrics"] == {"missed_share": 0.0}
        assert [e["kind"] for e in crud.list_events(db, good)] == ["storage_error", "recovered"]
        assert crud.get_run(db, bad)["status"] == "running"


def test_mark_interrupted(st: Storage) -> None:
    r1, r2, r3 = new_run(st), new_run(st), new_run(st)
    st.write(lambda db: crud.update_run(db, r2, status="running"))
    st.write(lambda db: crud.update_run(db, r3, status="completed"))
    ids = st.write(lambda db: crud.mark_interrupted(db, reason="crash"))
    assert ids == [r1, r2]
    with st.reader() as db:
        assert crud.get_run(db, r3)["status"] == "completed"
        assert crud.get_run(db, r2)["incomplete_reason"] == "crash"
