"""Server-run acceptance bench (issue 9's last target): rotation through the API, console open.

``python bench/acceptance.py --json`` starts a real ``encbilat serve`` on 127.0.0.1 (temp
database), opens one headless Chromium on the console's Live page for the whole bench,
and runs two real-time trials through ``POST /api/v1/runs`` (default ffdhe2048, 10 ms,
20 s, free motion):

1. ``rotation``: keys of both nodes rotated through ``POST /api/v1/keys/rotate``
   (``node: "both"``) at 5 s and at 10 s after the run started;
2. ``no_rotation``: the same run without rotation (the reference).

Printed JSON: ``calibration`` (the µs of one 2048-bit modmul, as every bench), then per
trial: ``status``/``outcome``, ``safe_hold_events`` and ``fault_events`` (the run's
events of those kinds, plus ``safe_hold_steps`` and ``faults`` from the nodes'
counters), ``stored_periods``/``expected_periods``/``stored_share`` (rows stored ÷
duration ÷ period), ``tracking_error_max_deg`` per joint, ``deadline_misses`` and
``miss_rate``, the rotations sent and the key events seen. ``targets`` says whether the
issue's acceptance holds: completed, no safe hold or fault event, ≥ 99 % of periods
stored, and the max tracking error with rotation no worse than without (within
``--error-tolerance``, default 10 %, as two runs of a simulated operator differ slightly).

Figures from a shared machine are comparable only within one run.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # bench/server.py would shadow the server package
sys.path.insert(0, str(ROOT))


def _console_module() -> Any:
    """bench/console.py (its ``Server`` and ``_browsers``), loaded by path."""
    spec = importlib.util.spec_from_file_location("_bench_console", ROOT / "bench" / "console.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_FINAL = ("completed", "stopped", "failed", "aborted", "cancelled")
_KEY_EVENTS = ("key_rotation_started", "key_announced", "key_switched", "peer_key_in_use",
               "key_retired", "key_rotation_failed", "peer_key_failed")


def _wait_running(srv: Any, run_id: int, timeout: float) -> float:
    """Wait until the run is running (its nodes stepping); returns time.monotonic() then."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = srv.api("GET", f"/runs/{run_id}")
        if run.get("status") == "running":
            return time.monotonic()
        if run.get("status") in _FINAL:
            raise RuntimeError(f"run {run_id} ended before running: {run.get('status')}")
        time.sleep(0.1)
    raise TimeoutError(f"run {run_id} did not start")


def _wait_final(srv: Any, run_id: int, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = srv.api("GET", f"/runs/{run_id}")
        if run.get("status") in _FINAL:
            return run
        time.sleep(0.5)
    raise TimeoutError(f"run {run_id} did not finish")


def _event_kind(ev: dict[str, Any]) -> str:
    return str(ev.get("kind") or ev.get("type") or ev.get("event") or "")


def _trial(srv: Any, args: argparse.Namespace, rotate_at: list[float]) -> dict[str, Any]:
    run = srv.api("POST", "/runs", json={
        "scenario": args.scenario, "kind": "realtime", "mode": "encrypted",
        "group": args.group, "period_s": args.period_ms / 1000, "duration_s": args.duration})
    run_id = int(run["id"])
    t0 = _wait_running(srv, run_id, 120)
    rotations: list[dict[str, Any]] = []
    for at in sorted(rotate_at):
        time.sleep(max(0.0, t0 + at - time.monotonic()))
        t_req = time.monotonic()
        try:
            res = srv.api("POST", "/keys/rotate", json={"node": "both"})
            rotations.append({"at_s": round(t_req - t0, 2),
                              "epochs": [k.get("epoch") for k in res.get("keys") or []
                                         if isinstance(k, dict)]})
        except Exception as exc:  # a refused rotation is a finding, not a crash
            rotations.append({"at_s": round(t_req - t0, 2), "error": str(exc)})
    run = _wait_final(srv, run_id, args.duration + 120)
    events = run.get("events") or []
    kinds = [_event_kind(e) for e in events]
    metrics = run.get("metrics") or {}
    period = args.period_ms / 1000
    expected = round(args.duration / period)
    stored = int(run.get("n_samples") or metrics.get("steps") or 0)
    misses = metrics.get("deadline_misses")
    safety = metrics.get("safety") or {}
    return {
        "run_id": run_id, "status": run.get("status"), "outcome": run.get("outcome"),
        "rotations": rotations,
        "safe_hold_events": sum(1 for k in kinds if "safe_hold" in k),
        "fault_events": sum(1 for k in kinds if "fault" in k),
        "safe_hold_steps": safety.get("safe_hold_steps"), "faults": safety.get("faults"),
        "key_events": {k: kinds.count(k) for k in _KEY_EVENTS if k in kinds},
        # what went wrong, if anything (the first few such events as the run stored them)
        "incidents": [e for e, k in zip(events, kinds)
                      if any(w in k for w in ("safe_hold", "fault", "stall", "fail"))][:8],
        "stored_periods": stored, "expected_periods": expected,
        "stored_share": round(stored / expected, 4) if expected else None,
        "tracking_error_max_deg": metrics.get("tracking_error_max_deg"),
        "deadline_misses": misses,
        "deadline_misses_by_node": metrics.get("deadline_misses_by_node"),
        "skipped_periods": metrics.get("skipped_periods"),
        "miss_rate": (round(float(misses) / (2 * expected), 6)
                      if isinstance(misses, int | float) and expected else None),
    }


def _worst(err: Any) -> float | None:
    if isinstance(err, dict):
        vals = [float(v) for v in err.values() if isinstance(v, int | float)]
        return max(vals) if vals else None
    return float(err) if isinstance(err, int | float) else None


def _targets(rot: dict[str, Any], ref: dict[str, Any], tol: float) -> dict[str, Any]:
    e_rot, e_ref = _worst(rot["tracking_error_max_deg"]), _worst(ref["tracking_error_max_deg"])
    return {
        "completed": rot["status"] == "completed" and rot["outcome"] in (None, "completed"),
        "no_safe_hold_or_fault": rot["safe_hold_events"] == 0 and rot["fault_events"] == 0
        and not rot["safe_hold_steps"] and not rot["faults"],
        "stored_99pct": bool(rot["stored_share"] and rot["stored_share"] >= 0.99),
        "tracking_no_worse": (e_rot is not None and e_ref is not None
                              and e_rot <= e_ref * (1 + tol)),
        "rotations_done": sum(1 for r in rot["rotations"] if "error" not in r),
        "max_tracking_error_deg": {"rotation": e_rot, "no_rotation": e_ref},
    }


def main(argv: list[str] | None = None) -> int:
    """Run the acceptance bench; prints one JSON object."""
    p = argparse.ArgumentParser(prog="bench/acceptance.py", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object (the only format)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per trial")
    p.add_argument("--group", default="ffdhe2048", help="key group")
    p.add_argument("--period-ms", type=float, default=10.0, help="control period")
    p.add_argument("--scenario", default="free-motion", help="trial scenario")
    p.add_argument("--rotate-at", default="5,10",
                   help="seconds after the start at which both nodes rotate (comma list)")
    p.add_argument("--error-tolerance", type=float, default=0.10,
                   help="relative slack of 'tracking no worse' (two runs differ slightly)")
    p.add_argument("--no-browser", action="store_true", help="without the console page")
    args = p.parse_args(argv)
    try:
        rotate_at = [float(x) for x in args.rotate_at.split(",") if x.strip()]
    except ValueError:
        p.error(f"--rotate-at: expected seconds separated by commas, got {args.rotate_at!r}")
    if any(not 0 < t < args.duration for t in rotate_at):
        p.error("--rotate-at: every time must lie inside the trial (0 < t < --duration)")
    from encbilat.crypto.bench import calibration

    calib = calibration()
    console = _console_module()
    with tempfile.TemporaryDirectory(prefix="encbilat-bench-accept-") as tmp:
        srv = console.Server(Path(tmp))
        try:
            if args.no_browser:
                rot = _trial(srv, args, rotate_at)
                ref = _trial(srv, args, [])
            else:
                with console._browsers(srv, 1):  # one Live page for the whole bench
                    rot = _trial(srv, args, rotate_at)
                    ref = _trial(srv, args, [])
        finally:
            srv.stop()
    out = {"calibration": calib, "bench": "acceptance", "group": args.group,
           "period_ms": args.period_ms, "duration_s": args.duration,
           "scenario": args.scenario, "browser": not args.no_browser,
           "rotation": rot, "no_rotation": ref,
           "targets": _targets(rot, ref, args.error_tolerance),
           "calibration_end": calibration(repeats=3)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
