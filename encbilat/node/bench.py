"""``encbilat bench realtime [--json] [--duration S] [--cases G:T,...]``: real-time loop.

Runs a leader and a follower node as two processes on loopback (supervised, link
secret by pipe, SCHED_FIFO if permitted) for each (group, period) case and reports,
per case: deadline-miss rate, start-jitter p50/p99, compute p50/p99 (ms), stale-input
rate, and per group the shortest period with ≤ 0.1 % misses. Prints one JSON object.

Example::

    $ encbilat bench realtime --json --duration 8 --cases safe-128:0.001,ffdhe2048:0.01
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["main", "run_case"]

DEFAULT_CASES = ("safe-128:0.001,safe-128:0.002,safe-128:0.005,safe-128:0.01,"
                 "ffdhe2048:0.005,ffdhe2048:0.01")


def run_case(group_name: str, period_s: float, duration_s: float,
             priority: int | None = 10) -> dict[str, Any]:
    """Run one (group, period) case with two node processes; returns its statistics."""
    import numpy as np

    from encbilat.crypto.group import generate_group, get_group
    from encbilat.node.pair import NodePair, pair_configs

    grp = (generate_group(int(group_name.split("-")[1])) if group_name.startswith("safe-")
           else get_group(group_name))
    with tempfile.TemporaryDirectory(prefix="encb-bench-") as d:
        tmp = Path(d)
        cfgs = pair_configs(tmp, {"json": grp.to_json()}, period_s=period_s,
                            duration_s=duration_s, realtime_priority=priority)
        with NodePair(cfgs, tmp) as pair:
            recs = pair.wait_done(duration_s * 3 + 60)
    out: dict[str, Any] = {"group": group_name, "period_ms": period_s * 1e3,
                           "duration_s": duration_s}
    for rec in recs:
        n = len(rec)
        jit = np.asarray(rec["jitter_ms"])
        comp = np.asarray(rec["compute_ms"])
        out[rec.role] = {
            "steps": n,
            "miss_rate": float(np.mean(rec["deadline_miss"])) if n else None,
            "jitter_ms_p50": float(np.percentile(jit, 50)), "jitter_ms_p99":
            float(np.percentile(jit, 99)), "compute_ms_p50": float(np.percentile(comp, 50)),
            "compute_ms_p99": float(np.percentile(comp, 99)),
            "stale_rate": float(np.mean(rec["stale_input"])) if n else None,
        }
    out["miss_rate"] = max(out[r]["miss_rate"] for r in ("leader", "follower"))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; prints one JSON object."""
    p = argparse.ArgumentParser(prog="encbilat bench realtime", description=__doc__)
    p.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per case")
    p.add_argument("--cases", default=DEFAULT_CASES, help="GROUP:PERIOD_S,...")
    p.add_argument("--no-rt", action="store_true", help="do not ask for SCHED_FIFO")
    args = p.parse_args(argv)
    cases = []
    for item in args.cases.split(","):
        g, _, t = item.partition(":")
        cases.append((g.strip(), float(t)))
    results = [run_case(g, t, args.duration, None if args.no_rt else 10) for g, t in cases]
    best: dict[str, float | None] = {}
    for r in results:
        ok = r["miss_rate"] <= 0.001
        cur = best.get(r["group"])
        if ok and (cur is None or r["period_ms"] < cur):
            best[r["group"]] = r["period_ms"]
        best.setdefault(r["group"], None)
    print(json.dumps({"bench": "realtime", "cases": results,
                      "shortest_period_ms_le_0.1pct_misses": best}, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
