"""Sweep benchmark: the same sweep on the local process pool and on a Dask cluster.

A 16-point safe-128 sweep (free-motion, T = 20 ms, 6 s, seeds 0..15) through a real lab
server (``encbilat serve`` in a subprocess, SQLite in a temp dir):

1. the embedded local pool with 1 worker process (``batch_workers=1``);
2. a ``distributed.LocalCluster`` with 2 worker processes (1 thread each) on loopback,
   the server pointed at it with ``batch_cluster``.

Reported: wall time of each (POST /sweeps until the last point is stored), their ratio
(target ≥ 1.7× on 2 cores), after an untimed warm-up sweep of up to 8 short points on
each path (the cluster connection and the workers' imports), the mean per-run time
(started → ended, as the server records it) and the per-trial overhead of the cluster
path against the local pool:
``wall_cluster × workers / points − wall_local / points`` (what each trial costs beyond
the local pool's per-trial time, once the parallelism is taken out), and per path the
mean time each run spends beyond its own compute (``per_trial_overhead_s``: run time
minus simulated duration / real-time factor), with the difference between the paths.

The JSON starts with the machine calibration (µs per 2048-bit modular multiplication)
so numbers from different machines can be compared.

Usage::

    .venv/bin/python bench/sweep.py --json
    .venv/bin/python bench/sweep.py --json --points 4 --duration 1     # a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from encbilat.labproc import LabProcess  # noqa: E402 - after the path insert


def calibration() -> dict[str, Any]:
    """``encbilat.crypto.bench.calibration()`` if it exists, else a local measurement."""
    try:
        from encbilat.crypto import bench as cbench

        fn = getattr(cbench, "calibration", None)
        if callable(fn):
            return {"source": "encbilat.crypto.bench.calibration", **dict(fn())}
    except ImportError:
        pass
    import secrets

    import gmpy2

    # ffdhe2048-sized modulus: a random odd 2048-bit number is enough for mulmod timing
    m = gmpy2.mpz(secrets.randbits(2048) | (1 << 2047) | 1)
    a = gmpy2.mpz(secrets.randbits(2047))
    b = gmpy2.mpz(secrets.randbits(2047))
    n = 20_000
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        x = a
        for _ in range(n):
            x = x * b % m
        best = min(best, (time.perf_counter() - t0) / n)
    return {"source": "bench/sweep.py local (gmpy2 x*y % m, best of 5 x 20000)",
            "us_per_modmul_2048": best * 1e6}


class _Server(LabProcess):
    """``encbilat serve`` in a subprocess with the given settings (env vars)."""

    def __init__(self, tmp: Path, env: dict[str, str]) -> None:
        super().__init__(tmp, recovery_dir=tmp / "recovery", args=["--log-level", "warning"],
                         env={"ENCBILAT_VISER_ENABLED": "false",
                              "ENCBILAT_REALTIME_ENABLED": "false", **env})
        self.start()
        if not self.token:
            self.stop()
            raise RuntimeError("server printed no admin token:\n" + self.log_tail(30))


def _ts(iso: str) -> float:
    return datetime.fromisoformat(iso).timestamp()


def _run_sweep(server: _Server, base: dict[str, Any], grid: dict[str, list[Any]],
               timeout: float) -> dict[str, Any]:
    from encbilat.client import Lab

    with Lab(server.url, server.token, timeout=60) as lab:
        # warm-up (not timed): the server's first batch trial connects to the cluster
        # and each worker imports encbilat once; a lab cluster is long-lived
        t0 = time.perf_counter()
        warm = lab.sweep({**base, "duration_s": 0.2}, {"seed": list(range(8))[:len(
            grid["seed"])]}, name="bench warm-up")
        lab.wait_sweep(warm["id"], timeout=timeout, poll_s=0.05)
        warmup_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        sw = lab.sweep(base, grid, name="bench")
        done = lab.wait_sweep(sw["id"], timeout=timeout, poll_s=0.05)
        wall = time.perf_counter() - t0
        runs = [lab.run(p["run_id"]) for p in done["points"]]
        executor = lab.status().get("executor")
    per_run = [_ts(r["ended"]) - _ts(r["started"]) for r in runs if r["started"] and r["ended"]]
    rtf = [r["metrics"].get("realtime_factor") for r in runs]
    # run time (server's started -> ended) minus the trial's own compute time
    # (simulated duration / real-time factor): process start, imports, transfer, storing
    overhead = [_ts(r["ended"]) - _ts(r["started"]) - r["duration_s"] / f
                for r, f in zip(runs, rtf, strict=True) if r["started"] and r["ended"] and f]
    workers = {e["detail"]["worker"] for r in runs for e in r.get("events", [])
               if e.get("kind") == "cluster"}
    n = len(done["points"])
    return {
        "executor": executor, "warmup_wall_s": warmup_s, "status": done["status"],
        "outcomes": done["outcomes"],
        "points": n, "wall_s": wall, "wall_per_point_s": wall / n,
        "run_time_mean_s": statistics.fmean(per_run) if per_run else None,
        "run_time_max_s": max(per_run) if per_run else None,
        "realtime_factor_mean": statistics.fmean(x for x in rtf if x) if any(rtf) else None,
        "per_trial_overhead_s": statistics.fmean(overhead) if overhead else None,
        "cluster_workers_used": len(workers) if workers else None,
    }


def run(points: int = 16, duration: float = 6.0, period: float = 0.02,
        group: str = "safe-128", workers: int = 2, timeout: float = 1800.0) -> dict[str, Any]:
    """Run both phases and return the result dict (see the module docstring)."""
    from distributed import LocalCluster

    base = {"scenario": "free-motion", "mode": "encrypted", "group": group,
            "period_s": period, "duration_s": duration}
    grid = {"seed": list(range(points))}
    out: dict[str, Any] = {"calibration": calibration(), "benchmark": "sweep",
                           "config": {**base, "points": points, "cluster_workers": workers,
                                      "cpu_count": os.cpu_count()}}
    with tempfile.TemporaryDirectory(prefix="encbilat-bench-sweep-") as tmp_s:
        tmp = Path(tmp_s)
        (tmp / "local").mkdir()
        (tmp / "cluster").mkdir()
        srv = _Server(tmp / "local", {"ENCBILAT_BATCH_WORKERS": "1"})
        try:
            out["local_pool"] = _run_sweep(srv, base, grid, timeout)
        finally:
            srv.stop()
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          host="127.0.0.1", scheduler_port=0, dashboard_address=":0",
                          silence_logs=40) as cluster:
            srv = _Server(tmp / "cluster", {"ENCBILAT_BATCH_CLUSTER": cluster.scheduler_address})
            try:
                out["cluster"] = _run_sweep(srv, base, grid, timeout)
            finally:
                srv.stop()
    loc, cl = out["local_pool"], out["cluster"]
    out["speedup"] = loc["wall_s"] / cl["wall_s"]
    out["target_speedup"] = 1.7
    out["meets_target"] = out["speedup"] >= 1.7
    out["cluster_overhead_per_trial_s"] = cl["wall_s"] * workers / points - loc["wall_s"] / points
    if loc["run_time_mean_s"] and cl["run_time_mean_s"]:
        out["run_time_overhead_s"] = cl["run_time_mean_s"] - loc["run_time_mean_s"]
    if loc["per_trial_overhead_s"] is not None and cl["per_trial_overhead_s"] is not None:
        # > 0: the cluster path costs more per trial than the local pool (a spawned
        # process per trial there, warm worker processes here)
        out["cluster_minus_local_overhead_per_trial_s"] = (cl["per_trial_overhead_s"]
                                                          - loc["per_trial_overhead_s"])
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line: print the result as JSON (``--json``) or a short summary."""
    p = argparse.ArgumentParser(prog="bench/sweep.py", description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--points", type=int, default=16, help="sweep points (seeds 0..N-1)")
    p.add_argument("--duration", type=float, default=6.0, help="trial duration, s")
    p.add_argument("--period", type=float, default=0.02, help="control period, s")
    p.add_argument("--group", default="safe-128", help="ElGamal group")
    p.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes")
    args = p.parse_args(argv)
    if args.points < 1 or args.workers < 1 or args.duration <= 0:
        p.error("--points, --workers and --duration must be positive")
    res = run(points=args.points, duration=args.duration, period=args.period,
              group=args.group, workers=args.workers)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"local pool (1 worker): {res['local_pool']['wall_s']:.1f} s; cluster "
              f"({args.workers} workers): {res['cluster']['wall_s']:.1f} s; speedup "
              f"{res['speedup']:.2f}x (target 1.7x); cluster overhead per trial "
              f"{res['cluster_overhead_per_trial_s'] * 1000:.0f} ms")
    ok = res["local_pool"]["status"] == res["cluster"]["status"] == "completed"
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
