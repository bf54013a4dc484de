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
  the trial's deadline-miss rate.

Usage::

    .venv/bin/python bench/server.py --json                 # defaults: 8 s trials
    .venv/bin/python bench/server.py --json --duration 20 --clients 20
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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


class Server:
    """``encbilat serve`` in a subprocess (real backends) on a free loopback port."""

    def __init__(self, tmp: Path, db: Path) -> None:
        self.tmp, self.db = tmp, db
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.lines: list[str] = []
        env = {**os.environ, "PYTHONPATH": str(ROOT), "ENCBILAT_WRITER_INTERVAL_S": "0.1",
               "ENCBILAT_VISER_ENABLED": "false"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "encbilat.cli", "serve", "--port", str(self.port),
             "--db", str(db), "--recovery-dir", str(tmp / "recovery"),
             "--log-level", "warning"],
            cwd=tmp, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            bufsize=1)
        threading.Thread(target=self._pump, daemon=True).start()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError("server exited:\n" + "".join(self.lines))
            try:
                if httpx.get(self.url + "/api/v1/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        else:
            raise RuntimeError("server did not start:\n" + "".join(self.lines))
        self.token = next(ln.rsplit(":", 1)[1].strip() for ln in self.lines
                          if "admin token:" in ln)

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url + "/api/v1", timeout=120,
                            headers={"Authorization": f"Bearer {self.token}"})

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(60)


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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/server.py", description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--duration", type=float, default=8.0, help="each real-time trial, s")
    p.add_argument("--period", type=float, default=0.01, help="control period T, s")
    p.add_argument("--clients", type=int, default=20, help="concurrent API clients")
    p.add_argument("--samples", type=int, default=100_000, help="rows of the export run")
    args = p.parse_args(argv)
    from encbilat.crypto.bench import calibration

    calib = calibration()  # issue 9: every bench JSON starts with the calibration

    with tempfile.TemporaryDirectory(prefix="encbilat-bench-server-") as tmp_s:
        tmp = Path(tmp_s)
        db = tmp / "bench.db"
        ingest = build_db(db, args.samples)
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
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
