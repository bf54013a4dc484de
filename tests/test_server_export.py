"""Sample exports (issue 15) over a real server: every format against the stored float64
values bit for bit, window/decimation/columns for Parquet and Arrow, the schema metadata,
``Lab.samples(as_=...)``, and the API staying responsive while exports are in flight.

The database is built before the server starts (real SQLite file through the server's
storage layer), with values chosen to break naive formatting: NaN, ±inf, -0.0, the
smallest subnormal, 1/3, 2^53 and values needing 17 significant digits.
"""

from __future__ import annotations

import csv
import io
import json
import re
import sys
import threading
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_server_fakes import LabServer

from encbilat.client import Lab
from encbilat.record import column_meta
from server import crud
from server.export import column_units, csv_header, unit_of
from server.storage import Storage

COLS = ["t", "theta_l_yaw", "theta_f_yaw", "tau_l_yaw", "delta_l_yaw", "compute_ms_l",
        "step"]
CONFIG = {"scenario": "free-motion", "mode": "plain", "period_s": 0.01, "seed": 7,
          "overrides": {"amplitude": 0.25}}
N = 3000


def _data() -> np.ndarray:
    rng = np.random.default_rng(11)
    a = rng.standard_normal((N, len(COLS))) * 10.0 ** rng.integers(-20, 20, (N, len(COLS)))
    a[:, 0] = np.arange(N) * 0.01
    a[:, -1] = np.arange(N)
    special = [np.nan, np.inf, -np.inf, -0.0, 5e-324, 1 / 3, 2.0 ** 53, 0.1 + 0.2,
               1.7976931348623157e308, -2.2250738585072014e-308]
    for i, v in enumerate(special):
        a[5 + i, 1 + i % 5] = v
    a[100:200, 4] = np.nan         # a block of NaN only (the common case: plain mode)
    a[300, 2], a[300, 3] = np.inf, np.nan   # inf and NaN in one row
    return a


@pytest.fixture(scope="module")
def db_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("export") / "lab.db"


@pytest.fixture(scope="module")
def stored(db_path: Path) -> tuple[np.ndarray, int, int]:
    data = _data()
    st = Storage(db_path, batch_interval_s=0.01).open()
    try:
        def new_run(db: Any) -> int:
            return crud.create_run(db, kind="batch", scenario="free-motion", mode="plain",
                                   group="ffdhe2048", period_s=0.01, duration_s=N * 0.01,
                                   config=CONFIG, operator="test", status="completed")
        rid = st.write(new_run)
        # small batches first (as the real-time nodes store), then big ones: the
        # exports must coalesce 10-row chunks and split 500-row ones alike
        for i in range(0, 1000, 10):
            st.write(lambda db, c=data[i:i + 10]: crud.append_samples(db, rid, COLS, c))
        st.write(lambda db: crud.append_samples(db, rid, COLS, data[1000:]))
        st.write(lambda db: crud.update_run(db, rid, n_samples=N))
        empty = st.write(new_run)
    finally:
        st.close()
    return data, rid, empty


@pytest.fixture(scope="module")
def gapped(db_path: Path, stored: Any) -> tuple[np.ndarray, int]:
    """A run whose middle steps were stored last (a gap the final merge filled): its
    chunk numbers are not in step order, and its chunks span several export slices."""
    data = _data()[:1500]
    st = Storage(db_path, batch_interval_s=0.01).open()
    try:
        rid = st.write(lambda db: crud.create_run(
            db, kind="realtime", scenario="free-motion", mode="plain", group="ffdhe2048",
            period_s=0.01, duration_s=15.0, config=CONFIG, operator="test",
            status="completed"))
        for lo, hi in ((0, 400), (900, 1500), (400, 900)):  # the gap comes in last
            for i in range(lo, hi, 50):
                st.write(lambda db, c=data[i:i + 50]: crud.merge_samples(db, rid, COLS, c))
        st.write(lambda db: crud.update_run(db, rid, n_samples=len(data)))
    finally:
        st.close()
    return data, rid


@pytest.fixture(scope="module")
def server(stored: tuple[np.ndarray, int, int], gapped: Any, db_path: Path,
           tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("export-srv")
    # small slices (≈ 400 rows of 7 columns) so every export spans many worker tasks;
    # a 64 KiB in-memory bound so npz can be refused
    srv = LabServer(tmp, db=db_path, env={"ENCBILAT_EXPORT_CHUNK_BYTES": str(64 << 10),
                                     "ENCBILAT_EXPORT_MAX_BYTES": str(64 << 10),
                                     "ENCBILAT_VISER_ENABLED": "false"}).start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def c(server: LabServer):
    with server.client(server.admin_token) as cl:
        yield cl


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype="<f8").view("<u8")


def expected(data: np.ndarray, *, t0: float | None = None, t1: float | None = None,
             every: int = 1, columns: list[str] | None = None) -> np.ndarray:
    keep = np.ones(len(data), bool)
    if t0 is not None:
        keep &= data[:, 0] >= t0
    if t1 is not None:
        keep &= data[:, 0] <= t1
    keep &= np.arange(len(data)) % every == 0   # counted from the run's first row
    cols = columns or COLS
    return data[keep][:, [COLS.index(x) for x in cols]]


def envelope(arr: np.ndarray, buckets: int) -> np.ndarray:
    """The min/max envelope of the pre-export implementation (in-memory reference)."""
    if arr.shape[0] <= 2 * buckets:
        return arr
    t = arr[:, 0]
    edges = np.linspace(t[0], t[-1], buckets + 1)
    idx = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, buckets - 1)
    starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
    ends = np.r_[starts[1:], arr.shape[0]]
    out = np.empty((2 * len(starts), arr.shape[1]))
    with np.errstate(invalid="ignore"):
        out[0::2] = np.fmin.reduceat(arr, starts, axis=0)
        out[1::2] = np.fmax.reduceat(arr, starts, axis=0)
    out[0::2, 0] = t[starts]
    out[1::2, 0] = t[ends - 1]
    return out


def get(c: httpx.Client, rid: int, **params: Any) -> httpx.Response:
    r = c.get(f"/runs/{rid}/samples", params=params)
    assert r.status_code == 200, r.text
    return r


def parquet_rows(raw: bytes) -> tuple[list[str], np.ndarray, pa.Schema]:
    t = pq.read_table(io.BytesIO(raw))
    return t.column_names, np.column_stack([t.column(i).to_numpy() for i in
                                            range(t.num_columns)]), t.schema


def arrow_rows(raw: bytes) -> tuple[list[str], np.ndarray, pa.Schema]:
    t = pa.ipc.open_stream(raw).read_all()
    return t.column_names, np.column_stack([t.column(i).to_numpy() for i in
                                            range(t.num_columns)]), t.schema


READERS = {"parquet": parquet_rows, "arrow": arrow_rows}


# -- round trips ------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["parquet", "arrow", "npz", "csv", "json"])
def test_exports_follow_step_order_after_a_merged_gap(c: httpx.Client, gapped: Any,
                                                      fmt: str) -> None:
    data, rid = gapped
    r = get(c, rid, format=fmt, every=3, t0=1.0)
    want = expected(data, every=3, t0=1.0)
    if fmt in READERS:
        _, got, _ = READERS[fmt](r.content)
    elif fmt == "npz":
        z = np.load(io.BytesIO(r.content))
        got = np.column_stack([z[name] for name in COLS])
    elif fmt == "csv":
        rows = list(csv.reader(io.StringIO(r.text)))
        assert rows[0][0].split(" ")[0] == "t"
        got = np.array([[float(x) for x in row] for row in rows[1:]])
    else:
        got = np.array([[np.nan if x is None else x for x in row]
                        for row in r.json()["rows"]], dtype=float)
    assert got.shape == want.shape
    assert np.array_equal(got[:, -1], want[:, -1])  # the steps, in order
    if fmt in ("parquet", "arrow", "npz"):
        assert np.array_equal(bits(got), bits(want))


@pytest.mark.parametrize("fmt", ["parquet", "arrow", "npz"])
def test_binary_formats_carry_the_stored_bits(c: httpx.Client, stored: Any, fmt: str) -> None:
    data, rid, _ = stored
    if fmt == "npz":  # in memory, under the test server's 64 KiB bound: the first 5 s
        data = expected(data, t1=5.0)
    raw = get(c, rid, format=fmt, **({"t1": 5.0} if fmt == "npz" else {})).content
    if fmt == "npz":
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            cols = [str(x) for x in z["columns"]]
            got = np.column_stack([z[x] for x in cols])
    else:
        cols, got, _ = READERS[fmt](raw)
    assert cols == COLS
    np.testing.assert_array_equal(bits(got), bits(data))


SIG17 = re.compile(r"^-?(\d+)(?:\.(\d+))?(?:e[+-]?\d+)?$")


def _significant_digits(tok: str) -> int:
    m = SIG17.match(tok)
    assert m, f"not a decimal number: {tok!r}"
    return len((m.group(1) + (m.group(2) or "")).lstrip("0").rstrip("0")) or 1


def test_csv_round_trips_to_17_significant_digits(c: httpx.Client, stored: Any) -> None:
    data, rid, _ = stored
    text = get(c, rid, format="csv").text
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == csv_header(COLS) and len(rows) == N + 1
    toks = np.array(rows[1:])
    got = toks.astype(float)
    np.testing.assert_array_equal(bits(got), bits(data))
    finite = np.isfinite(data)
    assert set(toks[~finite].tolist()) == {"nan", "inf", "-inf"}
    assert max(_significant_digits(t) for t in toks[finite].tolist()) <= 17
    assert toks[5, 1] == "nan" and toks[6, 2] == "inf" and toks[7, 3] == "-inf"
    assert toks[300, 2] == "inf" and toks[300, 3] == "nan"


def test_json_round_trips_finite_values_and_nulls_the_rest(c: httpx.Client,
                                                          stored: Any) -> None:
    data, rid, _ = stored
    js = get(c, rid).json()   # format=json is the default
    assert js["run_id"] == rid and js["columns"] == COLS and len(js["rows"]) == N
    got = np.array([[np.nan if v is None else v for v in row] for row in js["rows"]])
    finite = np.isfinite(data)
    np.testing.assert_array_equal(bits(got[finite]), bits(data[finite]))
    assert all(js["rows"][i][j] is None for i, j in zip(*np.nonzero(~finite)))


# -- window, decimation, columns, buckets ----------------------------------------------
QUERIES = [
    {"t0": 3.0, "t1": 12.345},
    {"every": 7},
    {"t0": 5.05, "t1": 20.0, "every": 3, "columns": ["tau_l_yaw", "theta_l_yaw"]},
    {"columns": ["t", "delta_l_yaw"]},
    {"t0": 100.0},                    # past the end: no rows, right schema
]


@pytest.mark.parametrize("fmt", ["parquet", "arrow"])
@pytest.mark.parametrize("q", QUERIES, ids=lambda q: ",".join(q))
def test_columnar_window_decimation_and_columns(c: httpx.Client, stored: Any, fmt: str,
                                                q: dict[str, Any]) -> None:
    data, rid, _ = stored
    params = {**q, "format": fmt}
    want_cols = None
    if "columns" in q:
        params["columns"] = ",".join(q["columns"])
        want_cols = q["columns"] if "t" in q["columns"] else ["t", *q["columns"]]
    cols, got, schema = READERS[fmt](get(c, rid, **params).content)
    ref = expected(data, t0=q.get("t0"), t1=q.get("t1"), every=q.get("every", 1),
                   columns=want_cols)
    assert cols == (want_cols or COLS)
    assert got.shape == ref.shape
    np.testing.assert_array_equal(bits(got), bits(ref))
    assert json.loads(schema.metadata[b"encbilat.query"])["every"] == q.get("every", 1)


@pytest.mark.parametrize("fmt", ["parquet", "arrow", "json", "csv"])
def test_buckets_envelope_matches_the_in_memory_reference(c: httpx.Client, stored: Any,
                                                          fmt: str) -> None:
    data, rid, _ = stored
    sub = ["theta_l_yaw", "delta_l_yaw"]
    ref = envelope(expected(data, t0=1.0, t1=27.0, columns=["t", *sub]), 37)
    r = get(c, rid, format=fmt, buckets=37, t0=1.0, t1=27.0, columns=",".join(sub))
    if fmt in READERS:
        _, got, _ = READERS[fmt](r.content)
    elif fmt == "csv":
        got = np.array(list(csv.reader(io.StringIO(r.text)))[1:], dtype=float)
    else:
        got = np.array([[np.nan if v is None else v for v in row] for row in r.json()["rows"]])
    assert got.shape == ref.shape == (74, 3)
    np.testing.assert_array_equal(bits(got), bits(ref))
    # few rows: the envelope is the rows themselves
    _, small, _ = arrow_rows(get(c, rid, format="arrow", buckets=50, t0=0, t1=0.5).content)
    np.testing.assert_array_equal(bits(small), bits(expected(data, t0=0, t1=0.5)))


def test_schema_metadata_has_config_outcome_and_units(c: httpx.Client, stored: Any) -> None:
    _, rid, _ = stored
    for fmt in READERS:
        _, _, schema = READERS[fmt](get(c, rid, format=fmt, columns="tau_l_yaw").content)
        meta = {k.decode().removeprefix("encbilat."): json.loads(v)
                for k, v in schema.metadata.items()
                if k.startswith(b"encbilat.")}
        assert meta["config"] == CONFIG
        # issue-10 outcome when the server has it, else the status (shared contract)
        assert meta["outcome"] == "completed" and meta["run"]["outcome"] == "completed"
        assert meta["run"]["id"] == rid and meta["run"]["scenario"] == "free-motion"
        assert meta["units"] == {"t": "s", "tau_l_yaw": "Nm"}
        assert schema.field("t").metadata == {b"unit": b"s"}
        assert schema.field("tau_l_yaw").metadata[b"unit"] == b"Nm"


def test_units_of_record_columns() -> None:
    from encbilat.trial import TrialConfig, run_trial

    cols = run_trial(TrialConfig(scenario="free-motion", mode="plain",
                                 duration_s=0.05)).record.columns
    units = column_units(cols)
    assert units["t"] == "s" and units["theta_f_pitch"] == "rad"
    assert units["omega_l_yaw"] == "rad/s" and units["i_cmd_f_yaw"] == units["i_l_yaw"] == "A"
    assert units["tau_d_l_pitch"] == units["tau_f_yaw"] == units["f_hat_l_yaw"] == "Nm"
    assert units["compute_ms_l"] == units["jitter_ms_f"] == "ms"
    assert units["delta_l_yaw"] == "A" and units["sink_deg"] == "°"
    assert units["sat_l_yaw"] == units["step"] == units["contact"] == ""
    # the export's units are the shared column table's
    assert units == {m["name"]: m["unit"] for m in column_meta(cols)}
    assert {c: unit_of(c) for c in cols} == units


def test_csv_header_names_carry_units_and_read_unchanged(c: httpx.Client,
                                                        stored: Any) -> None:
    import pandas as pd

    data, rid, _ = stored
    text = get(c, rid, format="csv", t1=2.0).text
    head = text.split("\n", 1)[0].split(",")
    assert head == ["t [s]", "theta_l_yaw [rad]", "theta_f_yaw [rad]", "tau_l_yaw [Nm]",
                    "delta_l_yaw [A]", "compute_ms_l [ms]", "step"]
    want = expected(data, t1=2.0)
    # pandas: one header line, the names as written
    df = pd.read_csv(io.StringIO(text))
    assert list(df.columns) == head
    np.testing.assert_array_equal(bits(df.to_numpy()), bits(want))
    # numpy: genfromtxt(names=True) drops the brackets and joins with "_"
    rec = np.genfromtxt(io.StringIO(text), delimiter=",", names=True)
    assert rec.dtype.names == ("t_s", "theta_l_yaw_rad", "theta_f_yaw_rad", "tau_l_yaw_Nm",
                               "delta_l_yaw_A", "compute_ms_l_ms", "step")
    np.testing.assert_array_equal(bits(np.column_stack([rec[n] for n in rec.dtype.names])),
                                  bits(want))
    # units=false: bare names, same rows
    bare = get(c, rid, format="csv", t1=2.0, units="false").text
    assert bare.split("\n", 1)[0].split(",") == COLS
    assert bare.split("\n", 1)[1] == text.split("\n", 1)[1]


def test_empty_run_and_bad_requests(c: httpx.Client, stored: Any) -> None:
    _, rid, empty = stored
    cols, got, _ = arrow_rows(get(c, empty, format="arrow").content)
    assert cols == ["t"] and got.size == 0
    assert pq.read_table(io.BytesIO(get(c, empty, format="parquet").content)).num_rows == 0
    for fmt in ("json", "csv", "npz", "parquet", "arrow"):   # the envelope of no rows
        get(c, empty, format=fmt, buckets=3, columns="a,b")
    assert arrow_rows(get(c, empty, format="arrow", buckets=1, columns="x").content)[0] == [
        "t", "x"]
    # a run without samples yet (queued, starting) answers any columns with no rows
    js = get(c, empty, columns="theta_l_yaw").json()
    assert js["columns"] == ["t", "theta_l_yaw"] and js["rows"] == []
    assert get(c, empty, format="csv", columns="theta_l_yaw").text == "t [s],theta_l_yaw [rad]\n"
    for params, status, needle in [
        ({"format": "parquet", "columns": "nope"}, 422, "unknown columns"),
        ({"format": "arrow", "t0": 2, "t1": 1}, 422, "before t0"),
        ({"format": "parquet", "every": 2, "buckets": 5}, 422, "either"),
        ({"format": "feather"}, 422, "format"),
        ({"format": "arrow", "every": 0}, 422, "every"),
        ({"format": "npz"}, 413, "format=parquet"),   # 3000×7×8 B > ENCBILAT_EXPORT_MAX_BYTES
    ]:
        r = c.get(f"/runs/{rid}/samples", params=params)
        assert r.status_code == status, (params, r.text)
        assert needle in r.text, r.text
    assert c.get("/runs/999999/samples", params={"format": "parquet"}).status_code == 404
    # a window small enough for npz is served
    with np.load(io.BytesIO(get(c, rid, format="npz", t1=1.0).content)) as z:
        assert z["t"].shape == (101,)


# -- the client -------------------------------------------------------------------------
def test_lab_samples_as_each_kind(server: LabServer, stored: Any) -> None:
    import pandas as pd
    import polars as pl

    data, rid, _ = stored
    ref = expected(data, t0=2.0, t1=9.0, every=2, columns=["t", "theta_f_yaw", "delta_l_yaw"])
    kw = {"t0": 2.0, "t1": 9.0, "every": 2, "columns": ["theta_f_yaw", "delta_l_yaw"]}
    with Lab(server.url, str(server.admin_token)) as lab:
        d = lab.samples(rid, **kw)
        assert list(d) == ["t", "theta_f_yaw", "delta_l_yaw"]
        assert all(isinstance(v, np.ndarray) and v.dtype == np.float64 for v in d.values())
        np.testing.assert_array_equal(bits(np.column_stack(list(d.values()))), bits(ref))

        t = lab.samples(rid, as_="arrow", **kw)
        assert isinstance(t, pa.Table) and t.num_rows == len(ref)
        assert json.loads(t.schema.metadata[b"encbilat.config"]) == CONFIG

        df = lab.samples(rid, as_="pandas", **kw)
        assert isinstance(df, pd.DataFrame) and list(df.columns) == list(d)
        np.testing.assert_array_equal(bits(df.to_numpy()), bits(ref))
        assert df.attrs["outcome"] == "completed" and df.attrs["units"]["t"] == "s"

        pf = lab.samples(rid, as_="polars", **kw)
        assert isinstance(pf, pl.DataFrame) and pf.columns == list(d)
        np.testing.assert_array_equal(bits(pf.to_numpy()), bits(ref))

        full = lab.samples(rid, as_="polars")
        assert full.height == N and full["delta_l_yaw"].is_nan().sum() >= 100

        with pytest.raises(ValueError, match="expected one of"):
            lab.samples(rid, as_="excel")


@pytest.mark.parametrize(("kind", "module"), [("pandas", "pandas"), ("polars", "polars"),
                                              ("arrow", "pyarrow")])
def test_lab_samples_names_the_missing_extra(server: LabServer, stored: Any,
                                            monkeypatch: pytest.MonkeyPatch,
                                            kind: str, module: str) -> None:
    _, rid, _ = stored
    monkeypatch.setitem(sys.modules, module, None)   # import now raises ImportError
    with Lab(server.url, str(server.admin_token)) as lab:
        with pytest.raises(ImportError, match=rf"encbilat\[{kind}\]"):
            lab.samples(rid, as_=kind)


def test_lab_samples_numpy_without_pyarrow_uses_npz(server: LabServer, stored: Any,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    data, rid, _ = stored
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    with Lab(server.url, str(server.admin_token)) as lab:
        d = lab.samples(rid, t1=5.0)
    np.testing.assert_array_equal(bits(np.column_stack(list(d.values()))),
                                  bits(expected(data, t1=5.0)))


# -- responsiveness ---------------------------------------------------------------------
def test_health_and_runs_answer_while_ten_exports_are_in_flight(c: httpx.Client,
                                                                server: LabServer,
                                                                stored: Any) -> None:
    data, rid, _ = stored
    fmts = ["csv", "json", "arrow", "csv", "json", "arrow", "csv", "json", "arrow", "csv"]
    clients = [server.client(server.admin_token) for _ in fmts]
    streams = []
    try:
        # each export has answered its headers and is still going: the body is unread
        for cl, fmt in zip(clients, fmts):
            cm = cl.stream("GET", f"/runs/{rid}/samples", params={"format": fmt})
            resp = cm.__enter__()
            assert resp.status_code == 200
            streams.append((cm, resp, fmt))
        assert all(not resp.is_closed for _, resp, _ in streams)
        # and a plain request is answered while all ten are in flight
        assert c.get("/health").json()["status"] == "ok"
        assert c.get("/runs").json()["total"] >= 2
        # the parquet path (a worker task per export) answers while they are pending too
        parquet: list[bytes] = []
        th = threading.Thread(target=lambda: parquet.append(
            get(c, rid, format="parquet").content))
        th.start()
        th.join(120)
        assert parquet and pq.read_table(io.BytesIO(parquet[0])).num_rows == N
        assert all(not resp.is_closed for _, resp, _ in streams)
        # now read them: every export is complete and right
        for _cm, resp, fmt in streams:
            raw = resp.read()
            if fmt == "arrow":
                got = arrow_rows(raw)[1]
            elif fmt == "csv":
                got = np.array(list(csv.reader(io.StringIO(raw.decode())))[1:], dtype=float)
            else:
                rows = json.loads(raw)["rows"]
                got = np.array([[np.nan if v is None else v for v in r] for r in rows])
                fin = np.isfinite(data)
                got[~fin] = data[~fin]
            np.testing.assert_array_equal(bits(got), bits(data))
    finally:
        for cm, _, _ in streams:
            cm.__exit__(None, None, None)
        for cl in clients:
            cl.close()
