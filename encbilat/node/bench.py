"""``encbilat bench realtime [--json] [--duration S] [--cases G:T[:R],...]``: real-time loop.

Runs a leader and a follower node as two processes on loopback (supervised, link
secret by pipe, SCHED_FIFO if permitted) for each (group, period[, rotate-every])
case. The JSON starts with the machine's :func:`~encbilat.crypto.bench.calibration`
and reports per case and node:

- ``miss_rate``, ``max_jitter_ms``, start-jitter p50/p99, compute p50/p99 (ms),
  ``stale_rate``;
- ``cpu_fraction``: the node process's CPU time ÷ wall time of the stepping phase;
  ``spin_fraction``: the share of wall time spent busy-waiting before deadlines;
- ``pool_misses``: randomizers computed inside a step (should stay 0);
- ``phases``: the loop thread's CPU time per period and phase (online, send, refill,
  unmask, validation, rotation, spin, other) in ms and in modmul-times (µs of CPU ÷
  the calibration's 2048-bit modular multiplication), and ``crypto_modmuls``: online +
  send + refill + unmask + validation (the per-period crypto budget: ≤ 1500 at
  ffdhe2048);
- ``safe_holds``, ``faults``, ``rotations`` (key switches) and the events' kinds.

Per group it gives the shortest period with ≤ 0.1 % misses (cases without rotation).

Example::

    $ encbilat bench realtime --json --duration 8 --cases safe-128:0.001,ffdhe2048:0.01:5
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from encbilat.crypto.bench import calibration
from encbilat.crypto.group import generate_group, get_group
from encbilat.node.pair import NodePair, pair_configs

__all__ = ["main", "run_case"]

DEFAULT_CASES = ("safe-128:0.001,safe-128:0.002,safe-128:0.005,safe-128:0.01,"
                 "ffdhe2048:0.005,ffdhe2048:0.01,ffdhe2048:0.01:5")
#: loop-thread phases measured by the node (see RealtimeNode._rt_stats)
PHASES = ("online", "send", "refill", "unmask", "validation", "rotation", "spin")
CRYPTO_PHASES = ("online", "send", "refill", "unmask", "validation")


def _phases(stats: dict[str, Any], modmul_us: float) -> dict[str, Any]:
    periods = max(1, int(stats.get("periods") or 1))
    ns = dict(stats.get("phase_ns") or {})
    per_ms = {ph: ns.get(ph, 0) / periods / 1e6 for ph in PHASES}
    cpu_ms = float(stats.get("cpu_s") or 0.0) * 1e3 / periods
    # everything else the process spent CPU on (telemetry, records, the arm simulation,
    # the supervisor channel's threads)
    per_ms["other"] = max(0.0, cpu_ms - sum(per_ms.values()))
    to_mm = 1e3 / modmul_us
    crypto_ms = sum(per_ms[ph] for ph in CRYPTO_PHASES)
    return {"phase_ms": {k: round(v, 4) for k, v in per_ms.items()},
            "phase_modmuls": {k: round(v * to_mm, 1) for k, v in per_ms.items()},
            "crypto_ms": round(crypto_ms, 4), "crypto_modmuls": round(crypto_ms * to_mm, 1)}


def run_case(group_name: str, period_s: float, duration_s: float,
             priority: int | None = 10, *, rotate_every_s: float | None = None,
             modmul_us: float | None = None) -> dict[str, Any]:
    """Run one (group, period) case with two node processes; returns its statistics.

    ``rotate_every_s`` makes both nodes rotate their keys on that interval (both at
    once: the hardest case). ``modmul_us`` converts CPU time to modmul-times
    (default: a fresh :func:`~encbilat.crypto.bench.calibration`).
    """

    if modmul_us is None:
        modmul_us = float(calibration(repeats=3)["modmul_2048_us"])
    grp = (generate_group(int(group_name.split("-")[1])) if group_name.startswith("safe-")
           else get_group(group_name))
    extra: dict[str, Any] = {}
    if rotate_every_s:
        extra["rotate_every_s"] = float(rotate_every_s)
    with tempfile.TemporaryDirectory(prefix="encb-bench-") as d:
        tmp = Path(d)
        cfgs = pair_configs(tmp, {"json": grp.to_json()}, period_s=period_s,
                            duration_s=duration_s, realtime_priority=priority, **extra)
        with NodePair(cfgs, tmp) as pair:
            recs = pair.wait_done(duration_s * 3 + 60)
    out: dict[str, Any] = {"group": group_name, "period_ms": period_s * 1e3,
                           "duration_s": duration_s, "rotate_every_s": rotate_every_s}
    for rec in recs:
        n = len(rec)
        jit = np.asarray(rec["jitter_ms"])
        comp = np.asarray(rec["compute_ms"])
        meta = rec.meta
        stats = dict(meta.get("rt_stats") or {})
        events = list(meta.get("events") or [])
        kinds = sorted({e.get("kind") for e in events if e.get("kind")})
        counters = dict(meta.get("counters") or {})
        out[rec.role] = {
            "steps": n,
            "miss_rate": float(np.mean(rec["deadline_miss"])) if n else None,
            "max_jitter_ms": float(np.max(jit)) if n else None,
            "jitter_ms_p50": float(np.percentile(jit, 50)), "jitter_ms_p99":
            float(np.percentile(jit, 99)), "compute_ms_p50": float(np.percentile(comp, 50)),
            "compute_ms_p99": float(np.percentile(comp, 99)),
            "stale_rate": float(np.mean(rec["stale_input"])) if n else None,
            "cpu_fraction": stats.get("cpu_fraction"),
            "spin_fraction": stats.get("spin_fraction"),
            "pool_misses": int(counters.get("pool_misses", 0)),
            "phases": _phases(stats, modmul_us),
            "safe_holds": sum(1 for e in events if e.get("kind") == "safe_hold"),
            "faults": sum(1 for e in events if e.get("kind") == "fault"),
            "rotations": sum(1 for e in events if e.get("kind") == "key_switched"),
            "skipped_periods": int(counters.get("skipped_periods", 0)),
            "event_kinds": kinds,
        }
    out["miss_rate"] = max(out[r]["miss_rate"] for r in ("leader", "follower"))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; prints one JSON object."""
    p = argparse.ArgumentParser(prog="encbilat bench realtime", description=__doc__)
    p.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per case")
    p.add_argument("--cases", default=DEFAULT_CASES,
                   help="GROUP:PERIOD_S[:ROTATE_EVERY_S],... (default: %(default)s)")
    p.add_argument("--rotate-every", type=float, default=None, metavar="S",
                   help="rotate both nodes' keys every S seconds in every case that "
                   "does not give its own interval")
    p.add_argument("--no-rt", action="store_true", help="do not ask for SCHED_FIFO")
    args = p.parse_args(argv)
    if args.rotate_every is not None and not args.rotate_every > 0:
        p.error("--rotate-every: expected a positive number of seconds")

    calib = calibration()  # first: how fast the machine is right now
    cases = []
    for item in args.cases.split(","):
        parts = [x.strip() for x in item.split(":")]
        if len(parts) not in (2, 3):
            p.error(f"--cases: expected GROUP:PERIOD_S[:ROTATE_EVERY_S], got {item!r}")
        rot = float(parts[2]) if len(parts) == 3 else args.rotate_every
        cases.append((parts[0], float(parts[1]), rot))
    results = [run_case(g, t, args.duration, None if args.no_rt else 10, rotate_every_s=r,
                        modmul_us=float(calib["modmul_2048_us"])) for g, t, r in cases]
    best: dict[str, float | None] = {}
    for r in results:
        if r["rotate_every_s"]:
            continue
        ok = r["miss_rate"] <= 0.001
        cur = best.get(r["group"])
        if ok and (cur is None or r["period_ms"] < cur):
            best[r["group"]] = r["period_ms"]
        best.setdefault(r["group"], None)
    print(json.dumps({"calibration": calib, "bench": "realtime", "cases": results,
                      "shortest_period_ms_le_0.1pct_misses": best}, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
