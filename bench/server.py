"""Lab-server benchmark: API latency under load while a real-time trial runs.

Measures, in one run on this machine (numbers are compared as ratios, the machine is
shared and noisy):

* **ingest**: samples/s appended to SQLite through the server's storage writer
  (``crud.append_samples`` in 10-row batches, as the real-time nodes stream, and in
  1000-row batches, as batch trials store), building a 10⁵-sample run;
* **idle**: a real-time trial (two node processes, safe-128 encrypted, T = 10 ms)
  with the server otherwise idle — its deadline-miss rate;
* **load**: the same trial while 20 concurrent clients call ``GET /api/v1/runs`` and
  export the 10⁵-sample run as CSV — latency p50/p99 per endpoint, request rate, and
  the trial's deadline-miss rate;
* **fault** (:func:`fault_case`): SIGKILL the server during a real-time trial and
  restart it, 3 times — samples stored ÷ samples the nodes recorded (target 1.0).
* **exports** (issue 15, :func:`export_cases`): one CSV and one Parquet export of the
  10⁵-row run alone, a 6×10⁵-row Parquet export, 20 concurrent exports (CSV and
  Parquet alternating) with a ``GET /runs`` probe, and a real-time ffdhe2048 trial at
  T = 10 ms idle vs. with the 20 exports running (deadline misses).

The JSON starts with ``calibration`` (``encbilat.crypto.bench.calibration()``: µs of one
2048-bit modmul and one fixed-base exponentiation, measured at start).

Usage::

    .venv/bin/python bench/server.py --json                 # defaults: 8 s trials
    .venv/bin/python bench/server.py --json --duration 20 --clients 20
    .venv/bin/python bench/server.py --json --cases fault   # only the kill/restart case
    .venv/bin/python bench/server.py --json --cases export  # only the export cases
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from encbilat.labproc import LabProcess  # noqa: E402 - after the path fix-up


def _trial_columns() -> list[str]:
    from encbilat.trial import TrialConfig, run_trial

    rec = run_trial(TrialConfig(scenario="free-motion", mode="plain", duration_s=0.05)).record
    return list(rec.columns)


def build_db(db: Path, n_samples: int) -> dict[str, Any]:
    """Create the database with one completed run of ``n_samples`` rows; time the ingest."""
    from server import crud
    from server.storage import Storage

    cols = _trial_columns()
    rng = np.random.default_rng(0)
    storage = Storage(db, batch_interval_s=0.05).open()
    try:
        def new_run(db_: Any) -> int:
            return crud.create_run(db_, kind="batch", scenario="free-motion", mode="plain",
                                   group="ffdhe2048", period_s=0.01,
                                   duration_s=n_samples * 0.01, config={}, operator="bench",
                                   status="completed")

        out: dict[str, Any] = {"columns": len(cols)}
        for label, batch in (("rt_batches_10", 10), ("bulk_batches_1000", 1000)):
            rid = storage.write(new_run)
            n = n_samples if batch >= 1000 else min(n_samples, 20_000)
            data = rng.standard_normal((n, len(cols)))
            data[:, cols.index("t")] = np.arange(n) * 0.01
            if "step" in cols:
                data[:, cols.index("step")] = np.arange(n)
            t0 = time.perf_counter()
            for i in range(0, n, batch):
                chunk = data[i:i + batch]
                storage.write(lambda d, c=chunk, r=rid: crud.append_samples(d, r, cols, c))
            dt = time.perf_counter() - t0
            out[label] = {"samples": n, "seconds": round(dt, 3),
                          "samples_per_s": round(n / dt, 1)}
            out["export_run_id"] = rid
            storage.write(lambda d, r=rid, k=n: crud.update_run(d, r, n_samples=k))
        return out
    finally:
        storage.close()


class Server(LabProcess):
    """``encbilat serve`` in a subprocess (real backends) on a free loopback port.

    Started at construction; ``token`` is the admin token it printed, or the one given
    (a restart on the same database prints none).
    """

    def __init__(self, tmp: Path, db: Path, token: str | None = None) -> None:
        super().__init__(tmp, db=db, recovery_dir=tmp / "recovery",
                         env={"PYTHONPATH": str(ROOT), "ENCBILAT_WRITER_INTERVAL_S": "0.1",
                              "ENCBILAT_VISER_ENABLED": "false"},
                         args=["--log-level", "warning"])
        self.start()
        self.token = token or self.token
        if not self.token:
            self.stop()
            raise RuntimeError("the server printed no admin token:\n" + self.log_tail())

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url + "/api/v1", timeout=120,
                            headers={"Authorization": f"Bearer {self.token}"})

    @property
    def popen(self) -> subprocess.Popen[str]:
        """The running server process."""
        assert self.proc is not None
        return self.proc


def realtime_trial(c: httpx.Client, duration: float, period: float) -> dict[str, Any]:
    r = c.post("/runs", json={"scenario": "free-motion", "kind": "realtime",
                              "mode": "encrypted", "group": "safe-128",
                              "period_s": period, "duration_s": duration})
    r.raise_for_status()
    return dict(r.json())


def finish(c: httpx.Client, rid: int, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = c.get(f"/runs/{rid}").json()
        if run["status"] not in ("queued", "running"):
            return dict(run)
        time.sleep(0.2)
    raise TimeoutError(f"run {rid} did not finish")


def miss_stats(run: dict[str, Any]) -> dict[str, Any]:
    steps = int(run.get("n_samples") or 0)
    misses = int((run.get("metrics") or {}).get("deadline_misses", 0))
    # deadline_misses counts both nodes' steps
    out = {"status": run["status"], "steps": steps, "deadline_misses": misses,
           "miss_rate": round(misses / (2 * steps), 5) if steps else None}
    if run.get("forced") or (run.get("config") or {}).get("forced"):
        out["forced"] = True
    reason = run.get("fault_summary") or (run.get("incomplete_reason")
                                          if run["status"] != "completed" else None)
    if reason:
        out["reason"] = str(reason)[:300]
    return out


def percentiles(xs: list[float]) -> dict[str, Any]:
    if not xs:
        return {"n": 0}
    a = np.asarray(xs) * 1e3
    return {"n": len(xs), "p50_ms": round(float(np.percentile(a, 50)), 2),
            "p99_ms": round(float(np.percentile(a, 99)), 2),
            "max_ms": round(float(a.max()), 2)}


def load(srv: Server, clients: int, stop: threading.Event, export_id: int
         ) -> dict[str, list[float]]:
    lat: dict[str, list[float]] = {"list_runs": [], "csv_export": [], "errors": []}
    lock = threading.Lock()

    def work(i: int) -> None:
        with srv.client() as c:
            k = i
            while not stop.is_set():
                t0 = time.perf_counter()
                if k % 4 == 3:
                    r = c.get(f"/runs/{export_id}/samples", params={"format": "csv"})
                    key = "csv_export"
                else:
                    r = c.get("/runs", params={"limit": 50})
                    key = "list_runs"
                dt = time.perf_counter() - t0
                with lock:
                    lat[key if r.status_code == 200 else "errors"].append(dt)
                k += 1

    threads = [threading.Thread(target=work, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    lat["_threads"] = threads  # type: ignore[assignment]
    return lat


def fault_case(tmp: Path, *, repeats: int = 3, duration: float = 10.0, period: float = 0.01,
               kill_after: float = 4.0) -> dict[str, Any]:
    """Kill (SIGKILL) and restart the server during a real-time trial, ``repeats`` times.

    Each time: start a trial, kill the server ``kill_after`` s in, wait for the orphaned
    nodes' recovery files, restart on the same database, and compare the run's stored
    samples with the steps of the nodes' own records merged (what they recorded).
    """
    from encbilat.record import NodeRecord, TrialRecord

    db = tmp / "fault.db"
    rec_dir = tmp / "recovery"
    srv = Server(tmp, db)
    token = srv.token
    cases = []
    try:
        for _ in range(repeats):
            with srv.client() as c:
                rid = int(realtime_trial(c, duration, period)["id"])
                t0 = time.monotonic()
                while c.get(f"/runs/{rid}").json()["n_samples"] == 0:
                    if time.monotonic() - t0 > 60:
                        raise TimeoutError(f"run {rid} stored nothing")
                    time.sleep(0.1)
                time.sleep(max(0.0, kill_after - (time.monotonic() - t0)))
            srv.popen.send_signal(signal.SIGKILL)
            srv.popen.wait(30)
            names = [f"run-{rid}-{r}.npz" for r in ("leader", "follower")]
            deadline = time.monotonic() + 60
            while not all((rec_dir / n).exists() for n in names):
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no recovery files for run {rid}")
                time.sleep(0.1)
            recs = [NodeRecord.from_npz(rec_dir / n) for n in names]
            recorded = len(TrialRecord.from_nodes(*recs))
            srv = Server(tmp, db, token=token)
            with srv.client() as c:
                run = c.get(f"/runs/{rid}").json()
            stored = int(run["n_samples"])
            cases.append({"run_id": rid, "status": run["status"], "outcome": run.get("outcome"),
                          "stored": stored, "recorded": recorded,
                          "ratio": round(stored / recorded, 5) if recorded else None})
    finally:
        srv.stop()
    stored_all = sum(x["stored"] for x in cases)
    recorded_all = sum(x["recorded"] for x in cases)
    return {"repeats": repeats, "kill_after_s": kill_after, "duration_s": duration,
            "cases": cases, "stored_over_recorded": round(stored_all / recorded_all, 5)
            if recorded_all else None, "target": 1.0}
# -- issue 15: export cases ------------------------------------------------------------
def calibration() -> dict[str, Any]:
    """The library's calibration object (µs per 2048-bit modmul and fixed-base exp)."""
    from encbilat.crypto.bench import calibration as lib_calibration

    return {"source": "encbilat.crypto.bench.calibration", **lib_calibration()}


def build_big_run(db: Path, n_samples: int, *, period: float = 0.001,
                  batch: int = 100) -> int:
    """Add a completed run of ``n_samples`` rows × all record columns, stored as a
    real-time trial at 1/``period`` Hz is: consecutive steps (``step``, ``t`` = step ×
    period) in chunks of ``batch`` rows (the live rows of one storage-writer interval).

    Both columns matter: the archive orders and slices chunks by their first step, and
    random values there (an earlier version of this bench) stored one chunk per row
    under a handful of repeated steps, a shape no trial produces.
    """
    from server import crud
    from server.storage import Storage

    cols = _trial_columns()
    rng = np.random.default_rng(1)
    storage = Storage(db, batch_interval_s=0.05).open()
    try:
        rid = storage.write(lambda d: crud.create_run(
            d, kind="realtime", scenario="free-motion", mode="plain", group="ffdhe2048",
            period_s=period, duration_s=n_samples * period, config={}, operator="bench",
            status="completed"))
        for i in range(0, n_samples, 20_000):
            block = rng.standard_normal((min(20_000, n_samples - i), len(cols)))
            steps = i + np.arange(block.shape[0])
            block[:, cols.index("t")] = steps * period
            if "step" in cols:
                block[:, cols.index("step")] = steps

            def store(d: Any, b: np.ndarray = block) -> None:
                for j in range(0, b.shape[0], batch):
                    crud.append_samples(d, rid, cols, b[j:j + batch])

            storage.write(store)
        storage.write(lambda d: crud.update_run(d, rid, n_samples=n_samples))
        return int(rid)
    finally:
        storage.close()


def _export_once(c: httpx.Client, rid: int, fmt: str) -> tuple[float, int]:
    """Time one export to its last byte (the body is counted, not parsed)."""
    t0 = time.perf_counter()
    n = 0
    with c.stream("GET", f"/runs/{rid}/samples", params={"format": fmt}) as r:
        r.raise_for_status()
        for part in r.iter_raw():
            n += len(part)
    return time.perf_counter() - t0, n


def _timed(c: httpx.Client, rid: int, fmt: str, repeats: int) -> dict[str, Any]:
    runs = [_export_once(c, rid, fmt) for _ in range(repeats)]
    secs = [r[0] for r in runs]
    return {"format": fmt, "repeats": repeats, "bytes": runs[0][1],
            "median_s": round(float(np.median(secs)), 4), "min_s": round(min(secs), 4)}


def _client_proc(role: str, url: str, token: str, rid: int, fmt: str, stop: Any,
                 out: Any, ready: Any) -> None:
    """One client process: export ``fmt`` in a loop (role "export") or probe
    ``GET /runs`` every 20 ms (role "probe") until ``stop``; puts its latencies on
    ``out``. A process of its own: 20 clients reading 1.4 GB in one Python process
    would make its GIL, not the server, set the probe's latency."""
    lat: list[float] = []
    errors: list[str] = []
    with httpx.Client(base_url=url + "/api/v1", timeout=300,
                      headers={"Authorization": f"Bearer {token}"}) as c:
        ready.put(role)
        while not stop.is_set():
            try:
                if role == "export":
                    dt, _ = _export_once(c, rid, fmt)
                else:
                    t0 = time.perf_counter()
                    c.get("/runs", params={"limit": 50}).raise_for_status()
                    dt = time.perf_counter() - t0
                    time.sleep(0.02)
            except httpx.HTTPError as e:
                errors.append(repr(e)[:200])
                continue
            lat.append(dt)
    out.put((role, fmt, lat, errors))


class _Clients:
    """The client processes of :func:`concurrent_exports`; ``join`` collects them."""

    def __init__(self, procs: list[Any], stop: Any, out: Any, lat: dict[str, Any]) -> None:
        self.procs, self.stop, self.out, self.lat = procs, stop, out, lat

    def join(self, timeout: float) -> None:
        self.stop.set()
        for _ in self.procs:
            role, fmt, xs, errs = self.out.get(timeout=timeout)
            (self.lat["export"][fmt] if role == "export" else self.lat["list_runs"]).extend(xs)
            self.lat["errors"].extend(errs)
        for p in self.procs:
            p.join(timeout)


def concurrent_exports(srv: Server, rid: int, clients: int, stop: threading.Event,
                       formats: tuple[str, ...] = ("csv", "parquet")) -> dict[str, Any]:
    """Start ``clients`` processes exporting in a loop and one ``GET /runs`` probe
    process, and return once all run; ``lat["_threads"]`` holds one joinable that stops
    and collects them all once ``stop`` is set."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    mstop, out, ready = ctx.Event(), ctx.Queue(), ctx.Queue()
    lat: dict[str, Any] = {"export": {f: [] for f in formats}, "list_runs": [], "errors": []}
    procs = [ctx.Process(target=_client_proc, daemon=True,
                         args=("export", srv.url, srv.token, rid, formats[i % len(formats)],
                               mstop, out, ready)) for i in range(clients)]
    procs.append(ctx.Process(target=_client_proc, daemon=True,
                             args=("probe", srv.url, srv.token, rid, "", mstop, out, ready)))
    for p in procs:
        p.start()
    for _ in procs:  # every client is up (spawning 21 takes seconds on a loaded machine)
        ready.get(timeout=300)
    threading.Thread(target=lambda: (stop.wait(), mstop.set()), daemon=True).start()
    lat["_threads"] = [_Clients(procs, mstop, out, lat)]
    return lat


def export_cases(srv: Server, rid_1e5: int, rid_big: int, big_rows: int, *, clients: int,
                 duration: float, period: float, repeats: int = 3,
                 rows: int = 100_000) -> dict[str, Any]:
    """Issue 15's targets: single exports, a large Parquet, 20 concurrent, deadline misses.

    ``rid_1e5`` is the ``rows``-row run (10⁵ by default) used for single and concurrent
    exports; ``rid_big`` the ``big_rows``-row run for the large Parquet export.
    """
    out: dict[str, Any] = {"rows": rows}
    with srv.client() as c:
        _export_once(c, rid_1e5, "parquet")  # start the export workers, warm the cache
        _export_once(c, rid_1e5, "csv")
        out["single"] = {f: _timed(c, rid_1e5, f, repeats)
                             for f in ("csv", "parquet", "arrow", "json")}
        _export_once(c, rid_big, "parquet")
        out["parquet_big"] = {"rows": big_rows, **_timed(c, rid_big, "parquet", repeats)}

        idle = miss_stats(finish(c, _rt_trial(c, duration, period)["id"], duration + 60))
        stop = threading.Event()
        lat = concurrent_exports(srv, rid_1e5, clients, stop)  # the clients first
        t_load = time.perf_counter()
        rt = _rt_trial(c, duration, period)
        loaded = miss_stats(finish(c, rt["id"], duration + 120))
        stop.set()
        for t in lat.pop("_threads"):
            t.join(300)
        load_s = time.perf_counter() - t_load
    all_exports = [x for xs in lat["export"].values() for x in xs]
    out["concurrent"] = {
        "clients": clients, "seconds": round(load_s, 2), "errors": len(lat["errors"]),
        "error_samples": lat["errors"][:3],
        "list_runs": percentiles(lat["list_runs"]),
        "export_all": percentiles(all_exports),
        **{f"export_{f}": percentiles(v) for f, v in lat["export"].items()},
    }
    out["deadline_misses"] = {
        "trial": {"group": "ffdhe2048", "mode": "encrypted", "period_s": period,
                  "duration_s": duration},
        "idle": idle, "with_exports": loaded,
        "increase": None if idle["miss_rate"] is None or loaded["miss_rate"] is None
        else round(float(loaded["miss_rate"] - idle["miss_rate"]), 5),
    }
    out["targets"] = {
        "csv_single_le_0.3s": out["single"]["csv"]["median_s"] <= 0.3,
        "parquet_single_le_0.1s": out["single"]["parquet"]["median_s"] <= 0.1,
        "parquet_6e5_le_1s": out["parquet_big"]["median_s"] <= 1.0,
        "list_runs_p99_le_150ms": out["concurrent"]["list_runs"].get("p99_ms", 1e9) <= 150,
        "export_p99_le_5s": out["concurrent"]["export_all"].get("p99_ms", 1e9) <= 5000,
        "no_miss_increase": out["deadline_misses"]["increase"] is not None
        and out["deadline_misses"]["increase"] <= 0,
    }
    out["table"] = issue_table(out, calib=calibration())
    return out


def issue_table(out: dict[str, Any], *, calib: dict[str, Any]) -> list[dict[str, Any]]:
    """Issue 15's target table, one row per measure (value, unit, target, met), each
    with the calibration measured for it (the machine's speed at that moment)."""
    conc, dm = out["concurrent"], out["deadline_misses"]
    rows = [
        ("one CSV export, alone", out["single"]["csv"]["median_s"], "s", "<= 0.3"),
        ("one Parquet export, alone", out["single"]["parquet"]["median_s"], "s", "<= 0.1"),
        (f"{out['parquet_big']['rows']:.0e}-row Parquet export",
         out["parquet_big"]["median_s"], "s", "<= 1"),
        (f"{conc['clients']} concurrent exports: GET /runs p99",
         conc["list_runs"].get("p99_ms"), "ms", "<= 150"),
        (f"{conc['clients']} concurrent exports: export p99",
         conc["export_all"].get("p99_ms"), "ms", "<= 5000"),
        ("real-time ffdhe2048 @ 10 ms: deadline-miss rate, exports running vs idle",
         {"idle": dm["idle"]["miss_rate"], "with_exports": dm["with_exports"]["miss_rate"],
          "increase": dm["increase"]}, "misses/step", "no increase"),
    ]
    met = list(out["targets"].values())
    return [{"measure": m, "value": v, "unit": u, "target": t, "met": ok,
             "calibration": calib} for (m, v, u, t), ok in zip(rows, met)]


def _rt_trial(c: httpx.Client, duration: float, period: float) -> dict[str, Any]:
    """Start the ffdhe2048 real-time trial; forced when the preflight says this machine
    cannot keep the period (both trials of the comparison are then forced alike: the
    measure is the increase of misses, not their level)."""
    body = {"scenario": "free-motion", "kind": "realtime", "mode": "encrypted",
            "group": "ffdhe2048", "period_s": period, "duration_s": duration}
    r = c.post("/runs", json=body)
    if r.status_code == 422 and "preflight" in r.text:
        r = c.post("/runs", json={**body, "force": True})
    if r.status_code >= 400:
        raise RuntimeError(f"POST /runs: {r.status_code} {r.text[:500]}")
    return dict(r.json())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/server.py", description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--duration", type=float, default=8.0, help="each real-time trial, s")
    p.add_argument("--period", type=float, default=0.01, help="control period T, s")
    p.add_argument("--clients", type=int, default=20, help="concurrent API clients")
    p.add_argument("--samples", type=int, default=100_000, help="rows of the export run")
    p.add_argument("--big-samples", type=int, default=600_000,
                   help="rows of the large Parquet export run (export cases)")
    p.add_argument("--repeats", type=int, default=3, help="single exports timed per format")
    p.add_argument("--cases", default="load,export,fault",
                   help="comma-separated: load (ingest, idle, under load), export "
                   "(issue 15's export cases), fault (kill/restart the server)")
    args = p.parse_args(argv)
    cases = {x.strip() for x in args.cases.split(",") if x.strip()}
    unknown = cases - {"load", "fault", "export"}
    if unknown:
        p.error(f"--cases: unknown {sorted(unknown)}; expected load, fault or export")
    calib = calibration()  # issue 9: every bench JSON starts with the calibration
    fault: dict[str, Any] | None = None
    if "fault" in cases:
        with tempfile.TemporaryDirectory(prefix="encbilat-bench-fault-") as tmp_f:
            fault = fault_case(Path(tmp_f), period=args.period)
    if "load" not in cases:
        if "export" in cases:
            return export_main(args, calib, fault=fault)
        print(json.dumps({"calibration": calib, "bench": "server",
                          "machine_cpus": os.cpu_count(), "fault_kill_restart": fault},
                         indent=None if args.json else 2))
        return 0

    with tempfile.TemporaryDirectory(prefix="encbilat-bench-server-") as tmp_s:
        tmp = Path(tmp_s)
        db = tmp / "bench.db"
        ingest = build_db(db, args.samples)
        big_id = build_big_run(db, args.big_samples) if "export" in cases else 0
        srv = Server(tmp, db)
        try:
            with srv.client() as c:
                # warm-up: one CSV export (page cache) and the node start-up path
                t0 = time.perf_counter()
                csv = c.get(f"/runs/{ingest['export_run_id']}/samples",
                            params={"format": "csv"})
                csv.raise_for_status()
                single_export_s = time.perf_counter() - t0
                csv_rows = csv.text.count("\n") - 1
                idle_run = realtime_trial(c, args.duration, args.period)
                idle = miss_stats(finish(c, idle_run["id"], args.duration + 60))

                rt = realtime_trial(c, args.duration, args.period)
                stop = threading.Event()
                lat = load(srv, args.clients, stop, ingest["export_run_id"])
                t_load = time.perf_counter()
                loaded_run = finish(c, rt["id"], args.duration + 120)
                stop.set()
                for t in lat.pop("_threads"):  # type: ignore[attr-defined]
                    t.join(120)
                load_s = time.perf_counter() - t_load
                loaded = miss_stats(loaded_run)
                idle2_run = realtime_trial(c, args.duration, args.period)
                idle2 = miss_stats(finish(c, idle2_run["id"], args.duration + 60))
            exports = (export_cases(srv, ingest["export_run_id"], big_id, args.big_samples,
                                    clients=args.clients, duration=args.duration,
                                    period=args.period, repeats=args.repeats,
                                    rows=args.samples) if "export" in cases else None)
        finally:
            srv.stop()
    n_req = len(lat["list_runs"]) + len(lat["csv_export"])
    idle_rate = np.mean([x["miss_rate"] or 0.0 for x in (idle, idle2)])
    result = {
        "calibration": calib,
        "bench": "server",
        "machine_cpus": os.cpu_count(),
        "trial": {"group": "safe-128", "mode": "encrypted", "period_s": args.period,
                  "duration_s": args.duration, "nodes": 2},
        "ingest": ingest,
        "csv_export_single": {"rows": csv_rows, "seconds": round(single_export_s, 3)},
        "api_under_load": {
            "clients": args.clients, "seconds": round(load_s, 2),
            "requests": n_req, "requests_per_s": round(n_req / load_s, 1),
            "errors": len(lat["errors"]),
            "list_runs": percentiles(lat["list_runs"]),
            "csv_export_1e5": percentiles(lat["csv_export"]),
        },
        "deadline_misses": {
            "idle_before": idle, "under_load": loaded, "idle_after": idle2,
            "miss_rate_idle_mean": round(float(idle_rate), 5),
            "miss_rate_under_load": loaded["miss_rate"],
            "increase": None if loaded["miss_rate"] is None
            else round(float(loaded["miss_rate"] - idle_rate), 5),
        },
        "fault_kill_restart": fault,
        "exports": exports,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0


def export_main(args: argparse.Namespace, calib: dict[str, Any], *,
                fault: dict[str, Any] | None = None) -> int:
    """``--cases export``: a database with the two export runs, then :func:`export_cases`."""
    with tempfile.TemporaryDirectory(prefix="encbilat-bench-export-") as tmp_s:
        tmp = Path(tmp_s)
        db = tmp / "bench.db"
        t0 = time.perf_counter()
        ingest = build_db(db, args.samples)
        big_id = build_big_run(db, args.big_samples)
        build_s = time.perf_counter() - t0
        srv = Server(tmp, db)
        try:
            exports = export_cases(srv, ingest["export_run_id"], big_id, args.big_samples,
                                   clients=args.clients, duration=args.duration,
                                   period=args.period, repeats=args.repeats,
                                   rows=args.samples)
        finally:
            srv.stop()
    result = {"calibration": calib, "bench": "server", "cases": "export",
              "machine_cpus": os.cpu_count(), "columns": ingest["columns"],
              "build_db_s": round(build_s, 2), "exports": exports,
              "fault_kill_restart": fault}
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
