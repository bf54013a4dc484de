"""``encbilat group``: generate, inspect or validate ElGamal groups.

Examples::

    $ encbilat group generate --bits 128 --out g128.json   # fresh, INSECURE demo group
    $ encbilat group show ffdhe2048
    $ encbilat group show g128.json
    $ encbilat group validate g128.json

Groups below 2048 bits are demonstrations only: every command prints a warning on
stderr for them, and ``validate`` exits 0 (valid) but says so.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from encbilat.crypto.group import (
    FFDHE_NAMES,
    MAX_FRESH_BITS,
    MIN_FRESH_BITS,
    Group,
    generate_group,
    get_group,
)
from encbilat.errors import ConfigError

__all__ = ["main"]

_WARNING = ("WARNING: group {name} has a {bits}-bit prime and is INSECURE "
            "(demonstration only, e.g. reproducing the seed's 128-bit runs); "
            "use ffdhe2048 or larger for real security")


def _warn(group: Group) -> None:
    if not group.secure:
        print(_WARNING.format(name=group.name, bits=group.bits), file=sys.stderr)


def _load_file(path: str) -> Group:
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read group file {path!r}: {exc.strerror}") from exc
    except json.JSONDecodeError as exc:
        raise ConfigError(f"group file {path!r} is not JSON: {exc}") from exc
    return Group.from_json(data)


def _summary(group: Group) -> dict[str, Any]:
    d = group.to_json()
    d["q_bits"] = int(group.q.bit_length())
    d["default_exponent_bits"] = group.default_exponent_bits
    return d


def main(argv: Sequence[str]) -> int:
    """Entry point for ``encbilat group``; returns the exit code."""
    ap = argparse.ArgumentParser(prog="encbilat group",
                                 description="generate, inspect or validate ElGamal groups")
    sub = ap.add_subparsers(dest="cmd", required=True)
    gen = sub.add_parser("generate", help="generate a fresh safe-prime group (insecure)")
    gen.add_argument("--bits", type=int, default=128,
                     help=f"prime size, {MIN_FRESH_BITS}..{MAX_FRESH_BITS} (default 128)")
    gen.add_argument("--out", help="write the group JSON here instead of stdout")
    show = sub.add_parser("show", help="print a named group or a group file")
    show.add_argument("source", help=f"{', '.join(FFDHE_NAMES)}, safe-N, or a JSON file")
    val = sub.add_parser("validate", help="validate a group JSON file")
    val.add_argument("file")
    args = ap.parse_args(list(argv))

    if args.cmd == "generate":
        group = generate_group(args.bits)
        text = json.dumps(group.to_json(), indent=2)
        _warn(group)
        if args.out:
            Path(args.out).write_text(text + "\n")
            print(f"wrote {group.name} ({group.bits} bit) to {args.out}", file=sys.stderr)
        else:
            print(text)
        return 0
    if args.cmd == "show":
        src = args.source
        group = _load_file(src) if Path(src).is_file() else get_group(src)
        _warn(group)
        print(json.dumps(_summary(group), indent=2))
        return 0
    group = _load_file(args.file)
    _warn(group)
    state = "secure" if group.secure else "INSECURE (demonstration only)"
    print(f"valid: {group.name}, {group.bits}-bit safe prime, generator of order q; {state}")
    return 0
