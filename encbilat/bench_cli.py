"""``encbilat bench crypto|trial|realtime [--json] [options]``: run one benchmark.

Each benchmark prints one JSON object to stdout:

- ``crypto``   → :mod:`encbilat.node.period_bench` (one encrypted controller step per group)
- ``trial``    → :mod:`encbilat.trial.bench` (lock-step trial throughput)
- ``realtime`` → :mod:`encbilat.node.bench` (real-time node loop)

Example::

    $ encbilat bench crypto --json --groups safe-128,ffdhe2048
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

__all__ = ["BENCHES", "main"]

BENCHES: dict[str, str] = {
    "crypto": "encbilat.node.period_bench",
    "trial": "encbilat.trial.bench",
    "realtime": "encbilat.node.bench",
}

_USAGE = (
    "usage: encbilat bench {crypto,trial,realtime} [--json] [OPTIONS]\n\n"
    "Run one benchmark and print one JSON object. "
    "'encbilat bench NAME --help' lists the options of NAME."
)


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch to the benchmark module's ``main(argv)``; returns the exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(_USAGE)
        return 0 if args else 2
    name, rest = args[0], args[1:]
    module_name = BENCHES.get(name)
    if module_name is None:
        print(f"encbilat bench: unknown benchmark {name!r}; expected one of "
              f"{', '.join(BENCHES)}\n\n{_USAGE}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        print(f"encbilat bench {name}: the benchmark module {module_name} is not available "
              f"({exc}); it is not built yet or not installed", file=sys.stderr)
        return 2
    entry = getattr(module, "main", None)
    if entry is None:
        print(f"encbilat bench {name}: {module_name} has no main(argv)", file=sys.stderr)
        return 2
    return int(entry(rest) or 0)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
