"""``encbilat trial``: run one lock-step trial and print or save its results.

Example::

    $ encbilat trial --scenario free-motion --mode encrypted --group safe-128 \\
          --period-ms 20 --duration 8 --json
    {"tracking_error_max_deg": {"yaw": 0.6, "pitch": 1.1}, ...}

The default group is ffdhe2048 (secure); ``safe-128`` reproduces the seed and is
flagged insecure on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from encbilat.errors import ConfigError
from encbilat.trial import SCENARIOS, TrialConfig, run_trial
from encbilat.trial.config import CLI_MAX_DURATION_S

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``encbilat trial``."""

    p = argparse.ArgumentParser(
        prog="encbilat trial",
        description="Run one lock-step trial: leader and follower stepped in this process, "
        "as fast as the CPU allows, deterministic for a given seed.",
    )
    p.add_argument("--scenario", required=True, choices=sorted(SCENARIOS),
                   help="scenario preset")
    p.add_argument("--mode", choices=("plain", "encrypted"), default="encrypted",
                   help="controller implementation (default: encrypted)")
    p.add_argument("--group", default="ffdhe2048",
                   help="ElGamal group: safe-128 (insecure, the seed's), ffdhe2048, ffdhe3072, "
                   "ffdhe4096, or safe-N for 32<=N<=512 (default: ffdhe2048)")
    p.add_argument("--period-ms", type=float, default=None,
                   help="control period T in ms (default: the scenario's, 20 ms)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated duration in s (default: the scenario's; at most "
                   "600 s unless --allow-long)")
    p.add_argument("--allow-long", action="store_true",
                   help="allow trials (and scenario times set with --set) longer than 600 s")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument("--gamma-c", type=float, default=None, help="parameter scaling γ_c")
    p.add_argument("--gamma-p", type=float, default=None, help="signal scaling γ_p")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field (repeatable), e.g. --set block_stiffness=200")
    p.add_argument("--f-model", default=None, metavar="SOURCE",
                   help="f̂ used by the controllers: identified (default; fitted on the "
                   "simulated arm), seed (the paper's table), true, zero, or a JSON file "
                   "written by 'encbilat ident --out'")
    p.add_argument("--no-shadow", action="store_true",
                   help="skip the shadow plaintext controller (no δ)")
    p.add_argument("--out", type=Path, help="write one CSV row per step to this file")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _parse_override(text: str) -> tuple[str, Any]:

    if "=" not in text:
        raise ConfigError(f"--set expects KEY=VALUE; got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value: Any = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key, value


class _Progress:
    """A one-line progress bar on a terminal; silent when stderr is not a TTY."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self._last = -1

    def __call__(self, fraction: float) -> None:
        if not self.enabled:
            return
        pct = int(100 * min(max(fraction, 0.0), 1.0))
        if pct == self._last:
            return
        self._last = pct
        bar = "#" * (pct // 4)
        sys.stderr.write(f"\r[{bar:<25}] {pct:3d}%")
        sys.stderr.flush()

    def done(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "item"):
        return _jsonable(obj.item())
    return obj


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``encbilat trial``; returns the exit code."""

    args = build_parser().parse_args(argv)
    kwargs: dict[str, Any] = {
        "scenario": args.scenario,
        "mode": args.mode,
        "group": args.group,
        "seed": args.seed,
        "shadow": not args.no_shadow,
        "overrides": dict(_parse_override(s) for s in args.set),
    }
    if args.period_ms is not None:
        kwargs["period_s"] = args.period_ms / 1000.0
    if args.duration is not None:
        kwargs["duration_s"] = args.duration
    if args.gamma_c is not None:
        kwargs["gamma_c"] = args.gamma_c
    if args.gamma_p is not None:
        kwargs["gamma_p"] = args.gamma_p
    if args.f_model is not None:
        kwargs["f_model"] = args.f_model
    config = TrialConfig(**kwargs)
    if not args.allow_long:

        config.check_limits(CLI_MAX_DURATION_S, "encbilat trial's cap; pass --allow-long "
                            "to run longer")
    if args.mode == "encrypted" and not args.group.startswith("ffdhe"):
        print(f"warning: group {args.group!r} is a demonstration group and NOT secure; "
              "use ffdhe2048 or larger for real protection", file=sys.stderr)
    progress = _Progress(not args.quiet)
    result = run_trial(config, progress=progress)
    progress.done()
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        result.record.to_csv(args.out)
    metrics = _jsonable(result.metrics)
    if args.json:
        print(json.dumps(metrics, sort_keys=True))
    else:
        for key, value in metrics.items():
            print(f"{key:34s} {value}")
        if args.out is not None:
            print(f"{'samples written to':34s} {args.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
