"""Parameter sweep over the lab server: key group × control period, printed as a table.

Usage::

    $ encbilat serve &                       # prints the admin token on first start
    $ python examples/sweep.py --url http://127.0.0.1:8000 --token ebt_... \\
          --groups safe-128 ffdhe2048 --periods 0.02 0.005 --duration 2

Each cell is one batch (lock-step) trial; the table shows the follower's worst yaw and
pitch tracking error and the mean encrypted step time.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from encbilat.client import Lab, LabError


def _metric(metrics: dict[str, Any], *names: str) -> Any:
    """First metric found by dotted name (metrics differ between trial versions)."""
    for name in names:
        cur: Any = metrics
        for part in name.split("."):
            cur = cur.get(part) if isinstance(cur, dict) else None
        if cur is not None:
            return cur
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--token", default=os.environ.get("ENCBILAT_TOKEN"),
                   help="API token (operator); default $ENCBILAT_TOKEN")
    p.add_argument("--scenario", default="free-motion")
    p.add_argument("--mode", default="encrypted", choices=("plain", "encrypted"))
    p.add_argument("--groups", nargs="+", default=["safe-128", "ffdhe2048"])
    p.add_argument("--periods", nargs="+", type=float, default=[0.02, 0.005])
    p.add_argument("--duration", type=float, default=2.0)
    args = p.parse_args(argv)
    if not args.token:
        p.error("--token (or ENCBILAT_TOKEN) is required")
    rows = []
    with Lab(args.url, args.token) as lab:
        queued = []
        for group in args.groups:
            for period in args.periods:
                try:
                    run = lab.start_trial(args.scenario, mode=args.mode, group=group,
                                          period_s=period, duration_s=args.duration,
                                          tags=["sweep"])
                    queued.append((group, period, run["id"]))
                except LabError as exc:
                    rows.append((group, period, None, "refused", str(exc.detail)[:60],
                                 "", ""))
        for group, period, rid in queued:
            run = lab.wait(rid, progress=lambda f, r=rid: print(
                f"run {r}: {f:5.0%}", end="\r", file=sys.stderr))
            m = run["metrics"]
            rows.append((group, period, rid, run["status"],
                         _metric(m, "tracking_error_max_deg.yaw", "max_error_deg.yaw"),
                         _metric(m, "tracking_error_max_deg.pitch", "max_error_deg.pitch"),
                         _metric(m, "compute_ms_mean.leader", "compute_ms_mean",
                                 "compute_ms.mean")))
    print(f"\n{'group':<10} {'T [ms]':>7} {'run':>5} {'status':<10} "
          f"{'yaw err°':>9} {'pitch err°':>10} {'step ms':>8}")
    for group, period, rid, status, ey, ep, ms in rows:
        def f(v: Any) -> str:
            return f"{v:.3g}" if isinstance(v, int | float) else str(v or "")
        print(f"{group:<10} {period * 1e3:>7.1f} {rid or '':>5} {status:<10} {f(ey):>9} "
              f"{f(ep):>10} {f(ms):>8}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
