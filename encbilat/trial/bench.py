"""Trial benchmark: how much faster than real time the lock-step runner goes.

``python bench/trial.py --json`` (or ``encbilat bench trial --json``) prints one JSON
object ``{"results": [{"mode", "group", "period_ms", "realtime_factor", ...}, ...]}``
for ``free-motion`` plain and encrypted (safe-128, ffdhe2048) at T = 20 ms and 1 ms.
``realtime_factor`` is simulated seconds per wall second of the recorded control loop,
with both sides (including their randomizer refills) and the plant simulation on one
core; ``end_to_end_factor`` also counts the set-up (keys, Enc(Φ), tables) and the 0.5 s
brake pre-roll. Compare numbers of one run only (shared machine).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

from encbilat.crypto.bench import calibration
from encbilat.trial import TrialConfig, run_trial

__all__ = ["CASES", "main", "run_case"]

# (mode, group, period_ms, simulated seconds)
CASES: list[tuple[str, str | None, float, float]] = [
    ("plain", None, 20.0, 20.0),
    ("plain", None, 1.0, 4.0),
    ("encrypted", "safe-128", 20.0, 8.0),
    ("encrypted", "safe-128", 1.0, 2.0),
    ("encrypted", "ffdhe2048", 20.0, 8.0),
    ("encrypted", "ffdhe2048", 1.0, 1.0),
]


def run_case(mode: str, group: str | None, period_ms: float, duration_s: float,
             modmul_us: float | None = None) -> dict:
    """Run one free-motion trial and return its timing figures.

    ``phases`` gives per side and step the CPU time of online (outgoing + the
    controller steps), unmask (the peer's values), refill and other, in ms and (with
    ``modmul_us``, the calibration's 2048-bit modmul) in modmul-times.
    """

    config = TrialConfig(scenario="free-motion", mode=mode, group=group or "ffdhe2048",
                         period_s=period_ms / 1000.0, duration_s=duration_s, seed=0,
                         shadow=False)
    t0 = time.perf_counter()
    result = run_trial(config)
    wall = time.perf_counter() - t0
    m = result.metrics
    meta = result.record.meta
    loop_s = float(meta.get("wall_s") or wall)
    steps = len(result.record)
    return {
        "mode": mode,
        "group": group,
        "period_ms": period_ms,
        "simulated_s": duration_s,
        "steps": steps,
        # the recorded control loop only (both sides + plant simulation, one core)
        "realtime_factor": round(duration_s / loop_s, 3),
        "step_ms": round(1e3 * loop_s / max(steps, 1), 4),
        # everything: keys, Enc(Φ), tables, f̂, the 0.5 s brake pre-roll, the loop
        "wall_s": round(wall, 4),
        "setup_and_preroll_s": round(wall - loop_s, 4),
        "end_to_end_factor": round(duration_s / wall, 3),
        "tracking_error_max_deg": m.get("tracking_error_max_deg"),
        # online controller time per step and side (randomizer refill excluded)
        "compute_ms_mean": m.get("compute_ms_mean"),
        "phases": _phases(meta, modmul_us),
    }


def _phases(meta: dict, modmul_us: float | None) -> dict:
    """Per side and step: CPU ms (and modmul-times) of online, unmask, refill, other."""
    ns = meta.get("phase_ns") or {}
    steps = max(1, int(meta.get("phase_steps") or 1))
    loop_ms = float(meta.get("wall_s") or 0.0) * 1e3 / steps
    out: dict = {}
    for side, d in ns.items():
        per = {ph: v / steps / 1e6 for ph, v in d.items()}
        # the rest of the loop (plant simulation, records, the other side's share is
        # its own entry): half the loop's time per side minus the measured phases
        per["other"] = max(0.0, loop_ms / 2 - sum(per.values()))
        out[side] = {"phase_ms": {k: round(v, 4) for k, v in per.items()}}
        if modmul_us:
            out[side]["phase_modmuls"] = {k: round(v * 1e3 / modmul_us, 1)
                                          for k, v in per.items()}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the trial benchmark; prints JSON with ``--json``."""
    p = argparse.ArgumentParser(prog="bench/trial.py", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--scale", type=float, default=1.0,
                   help="multiply every simulated duration (e.g. 0.25 for a quick look)")
    args = p.parse_args(argv)

    calib = calibration()  # first: how fast the machine is right now
    results = [run_case(mode, group, period, dur * args.scale,
                        float(calib["modmul_2048_us"]))
               for mode, group, period, dur in CASES]
    out = {"calibration": calib, "benchmark": "trial", "results": results}
    if args.json:
        print(json.dumps(out))
    else:
        for r in results:
            print(f"{r['mode']:9s} {r['group'] or '-':10s} T={r['period_ms']:5.1f} ms  "
                  f"x{r['realtime_factor']:.2f} real time")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
