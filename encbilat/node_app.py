"""``encbilat node`` and ``encbilat arm-sim``: the node commands with trial/'s scenarios.

The node layer takes the scenario layer as a parameter (it sits below trial/); this
app-level module wires :data:`encbilat.trial.nodescene.TRIAL_SCENES` in.
"""

from __future__ import annotations

from collections.abc import Sequence

from encbilat.node import armsim
from encbilat.node import cli as node_cli
from encbilat.trial.nodescene import TRIAL_SCENES

__all__ = ["arm_sim_main", "node_main"]


def node_main(argv: Sequence[str] | None = None) -> int:
    """``encbilat node leader|follower --config FILE [--supervised]``."""
    return node_cli.main(argv, scenes=TRIAL_SCENES)


def arm_sim_main(argv: Sequence[str] | None = None) -> int:
    """``encbilat arm-sim --listen HOST:PORT --role ROLE [--scenario S]``."""
    return armsim.main(argv, scenes=TRIAL_SCENES)
