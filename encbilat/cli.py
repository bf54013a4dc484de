"""The ``encbilat`` command line.

Each subcommand lives in its own module with its own ``main(argv) -> int`` and its own
argparse parser, imported only when that subcommand runs: ``encbilat --help`` stays
fast, and the library commands never import the web stack.

Example::

    $ encbilat trial --scenario free-motion --mode encrypted --group safe-128 --json
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

from encbilat import __version__
from encbilat.errors import EncbilatError

__all__ = ["COMMANDS", "main"]

# name -> (module with main(argv), or "module:function", one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("server.cli", "run the lab server (REST API, console, 3D scene) on simulated arms"),
    "token": ("server.cli_token", "create, list or revoke API tokens in the server's database"),
    "trial": ("encbilat.trial.cli", "run one lock-step trial (both sides in this process)"),
    "plot": ("encbilat.trial.plot", "draw the seed's figure set from a trial CSV"),
    "ident": ("encbilat.trial.ident_cli", "identify the arm's nonlinear terms f(θ, ω)"),
    "node": ("encbilat.node_app:node_main", "run the leader or follower node in real time"),
    "arm-sim": ("encbilat.node_app:arm_sim_main",
                "serve a simulated arm over the remote-driver protocol"),
    "group": ("encbilat.crypto.cli", "generate, inspect or validate ElGamal groups"),
    "sweep": ("encbilat.sweep_cli", "run a parameter sweep on a lab server (one batch trial "
              "per grid point)"),
    "bench": ("encbilat.bench_cli", "run a benchmark (crypto, trial, realtime) and print JSON"),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = [
        f"usage: encbilat [--version] COMMAND [ARGS...]   (encbilat {__version__})",
        "",
        "Encrypted four-channel bilateral teleoperation.",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items()]
    lines += ["", "Run 'encbilat COMMAND --help' for the options of one command."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``encbilat`` console script; returns the process exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if args else 2
    if args[0] == "--version":
        print(f"encbilat {__version__}")
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"encbilat: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, _ = COMMANDS[name]
    module_name, _, entry = module_name.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        print(
            f"encbilat {name}: cannot import {module_name} ({exc}). "
            "Is the [server] extra installed? pip install -e '.[server]'",
            file=sys.stderr,
        )
        return 2
    try:
        return int(getattr(module, entry or "main")(rest) or 0)
    except EncbilatError as exc:
        print(f"encbilat {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"encbilat {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
