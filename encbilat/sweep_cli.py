"""``encbilat sweep``: run a parameter sweep on a lab server and show its progress.

Each grid point becomes one batch trial on the server (its local process pool or its
Dask cluster). Values are typed like JSON scalars (``1`` int, ``0.5`` float, ``true``
bool, anything else a string); ``period_ms`` / ``duration_ms`` are given in ms and sent
as ``period_s`` / ``duration_s``.

Example::

    $ export ENCBILAT_TOKEN=ebt_...            # an operator token
    $ encbilat sweep --base scenario=free-motion,mode=encrypted,duration_s=6 \\
          --grid group=safe-128,ffdhe2048 --grid period_ms=1,5,20 --json

Exit code: 0 when every point completed, 1 when some did not (failed, stopped,
cancelled), 2 on a refused request (e.g. a bad grid: the message names the field).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from encbilat.client import Lab, LabError

__all__ = ["build_parser", "main", "parse_assignments", "parse_value"]

_MS_FIELDS = {"period_ms": "period_s", "duration_ms": "duration_s"}
_OK = ("completed", "completed_with_faults")
_TABLE_METRICS = ("tracking_error_max_deg.yaw", "tracking_error_max_deg.pitch",
                  "compute_ms_mean.leader")


def parse_value(text: str) -> Any:
    """A command-line value as int, float, bool or str.

    >>> parse_value("5"), parse_value("0.02"), parse_value("true"), parse_value("safe-128")
    (5, 0.02, True, 'safe-128')
    """
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text.strip()


def _field(name: str, values: list[Any]) -> tuple[str, list[Any]]:
    if name in _MS_FIELDS:
        try:
            return _MS_FIELDS[name], [float(v) / 1000.0 for v in values]
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{name}: expected numbers in ms, got {values}"
                                             ) from None
    return name, values


def parse_assignments(text: str, *, many: bool) -> dict[str, Any]:
    """``"a=1,b=x"`` → ``{"a": 1, "b": "x"}`` (``many``: ``"a=1,2,3"`` → ``{"a": [1, 2, 3]}``).

    >>> parse_assignments("group=safe-128,ffdhe2048", many=True)
    {'group': ['safe-128', 'ffdhe2048']}
    >>> parse_assignments("scenario=free-motion,period_ms=20", many=False)
    {'scenario': 'free-motion', 'period_s': 0.02}
    """
    if many:
        name, sep, rest = text.partition("=")
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(
                f"--grid {text!r}: expected FIELD=V1,V2,... (e.g. period_ms=1,5,20)")
        values = [parse_value(v) for v in rest.split(",") if v.strip()] if rest else []
        key, vals = _field(name.strip(), values)
        return {key: vals}
    out: dict[str, Any] = {}
    for part in (p for p in text.split(",") if p.strip()):
        name, sep, value = part.partition("=")
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(
                f"--base {text!r}: expected FIELD=VALUE[,FIELD=VALUE...] or a .json file")
        key, vals = _field(name.strip(), [parse_value(value)])
        if key.startswith("overrides."):
            out.setdefault("overrides", {})[key.split(".", 1)[1]] = vals[0]
        else:
            out[key] = vals[0]
    return out


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``encbilat sweep``."""
    p = argparse.ArgumentParser(
        prog="encbilat sweep",
        description="Run a parameter sweep on a lab server: one batch trial per grid point.")
    p.add_argument("--url", default=os.environ.get("ENCBILAT_URL", "http://127.0.0.1:8000"),
                   help="server URL (default $ENCBILAT_URL or http://127.0.0.1:8000)")
    p.add_argument("--token-file", type=Path,
                   help="file holding an operator token (default: $ENCBILAT_TOKEN)")
    p.add_argument("--base", action="append", default=[], metavar="SPEC",
                   help="base trial: FIELD=VALUE[,FIELD=VALUE...] or a JSON file; repeatable")
    p.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2,...",
                   help="values of one field (run-request field, period_ms, duration_ms or "
                   "overrides.<scenario field>); repeatable")
    p.add_argument("--zip", action="store_true",
                   help="pair the i-th values of every --grid (default: every combination)")
    p.add_argument("--name", default="", help="a name for the sweep")
    p.add_argument("--tag", action="append", default=[], help="tag for every run; repeatable")
    p.add_argument("--notes", default="")
    p.add_argument("--no-wait", action="store_true", help="print the sweep id and return")
    p.add_argument("--timeout", type=float, default=None, help="give up waiting after s")
    p.add_argument("--json", action="store_true", help="print the finished sweep as JSON")
    return p


def _token(args: argparse.Namespace, p: argparse.ArgumentParser) -> str:
    if args.token_file is not None:
        try:
            return args.token_file.read_text(encoding="utf-8").strip()
        except OSError as exc:
            p.error(f"--token-file: {exc}")
    token = os.environ.get("ENCBILAT_TOKEN", "").strip()
    if not token:
        p.error("no token: set ENCBILAT_TOKEN or pass --token-file (an operator token; "
                "'encbilat token create --role operator')")
    return token


def _bar(sw: dict[str, Any], width: int = 30) -> str:
    frac = float(sw.get("progress") or 0.0)
    filled = round(frac * width)
    counts = sw.get("counts") or {}
    done = sum(v for k, v in counts.items() if k not in ("queued", "running"))
    extra = ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
    return (f"sweep {sw['id']} [{'#' * filled}{'.' * (width - filled)}] {frac:5.1%} "
            f"{done}/{sw['n_points']} points ({extra})")


def _table(sw: dict[str, Any]) -> str:
    fields = list(sw["fields"])
    cols = [m for m in _TABLE_METRICS if m in sw.get("metric_columns", [])]
    head = ["#", *fields, "outcome", *cols, "run"]
    rows = []
    for pt in sw["points"]:
        vals = [str(pt["index"]), *(str(pt["point"].get(f)) for f in fields),
                str(pt.get("outcome") or pt["status"])]
        for c in cols:
            v = pt["metrics"].get(c)
            vals.append(f"{v:.4g}" if isinstance(v, int | float) else "-")
        vals.append(str(pt["run_id"]))
        rows.append(vals)
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in [head, *rows])


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``encbilat sweep``; returns the exit code (see the module docstring)."""

    p = build_parser()
    args = p.parse_args(argv)
    try:
        base: dict[str, Any] = {}
        for spec in args.base:
            path = Path(spec)
            if spec.endswith(".json") and path.is_file():
                loaded = json.loads(path.read_text(encoding="utf-8"))
                if not isinstance(loaded, dict):
                    p.error(f"--base {spec}: expected a JSON object")
                base.update(loaded)
            else:
                base.update(parse_assignments(spec, many=False))
        grid: dict[str, list[Any]] = {}
        for spec in args.grid:
            grid.update(parse_assignments(spec, many=True))
    except (argparse.ArgumentTypeError, json.JSONDecodeError) as exc:
        p.error(str(exc))
    if not grid:
        p.error("give at least one --grid FIELD=V1,V2,...")
    token = _token(args, p)
    tty = sys.stderr.isatty()
    with Lab(args.url, token) as lab:
        try:
            sw = lab.sweep(base, grid, combine="zip" if args.zip else "product",
                           name=args.name, tags=args.tag, notes=args.notes)
        except LabError as exc:
            print(f"encbilat sweep: refused: {exc.detail}", file=sys.stderr)
            return 2
        print(f"encbilat sweep: sweep {sw['id']} with {sw['n_points']} points "
              f"(runs {sw['points'][0]['run_id']}..{sw['points'][-1]['run_id']})",
              file=sys.stderr)
        if args.no_wait:
            print(json.dumps({"id": sw["id"], "n_points": sw["n_points"]})
                  if args.json else sw["id"])
            return 0
        last = [""]

        def show(cur: dict[str, Any]) -> None:
            line = _bar(cur)
            if line != last[0]:
                last[0] = line
                print(("\r" + line) if tty else line, end="" if tty else "\n",
                      file=sys.stderr, flush=True)

        try:
            sw = lab.wait_sweep(sw["id"], progress=show, timeout=args.timeout)
        except TimeoutError as exc:
            print(f"\nencbilat sweep: {exc}", file=sys.stderr)
            return 1
        if tty:
            print(file=sys.stderr)
    if args.json:
        print(json.dumps(sw, indent=2))
    else:
        print(_table(sw))
    ok = all((pt.get("outcome") or pt["status"]) in _OK for pt in sw["points"])
    return 0 if ok else 1
