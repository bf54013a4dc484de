"""``encbilat arm-sim``: a simulated arm of a scenario served over the remote-arm
protocol (:mod:`encbilat.plant.remote`), for testing a node against a separate arm
process.

Example::

    encbilat arm-sim --listen 127.0.0.1:7001 --role follower --scenario hard-contact
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from encbilat.node.config import parse_address
from encbilat.node.plant import SceneSource, make_sim_arm
from encbilat.plant.presets import arm_names
from encbilat.plant.remote import ArmServer

__all__ = ["main"]


def main(argv: Sequence[str] | None = None, *, scenes: SceneSource) -> int:
    """``encbilat arm-sim``: serve a simulated arm over the bridge protocol.

    ``scenes``: the scenario layer (:data:`encbilat.trial.nodescene.TRIAL_SCENES`).
    """

    p = argparse.ArgumentParser(
        prog="encbilat arm-sim",
        description="Serve a simulated arm over the "
        "remote-arm TCP protocol (see encbilat.plant.remote).",
    )
    p.add_argument(
        "--listen",
        required=True,
        metavar="HOST:PORT",
        help="address to listen on (loopback unless you mean it)",
    )
    p.add_argument(
        "--role",
        choices=("leader", "follower"),
        required=True,
        help="which arm: the leader gets the scenario's operator, the follower its environment",
    )
    p.add_argument("--scenario", default="free-motion", help="scenario preset")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--arm", choices=arm_names(), default="seed", help="arm preset (its joints)")
    args = p.parse_args(argv)
    host, port = parse_address(args.listen, "--listen")
    arm = make_sim_arm(args.role, args.scenario, {}, args.seed, scenes, args.arm)
    server = ArmServer(arm, host, port)
    print(
        f"arm-sim ({args.role}, {args.scenario}) listening on "
        f"{server.address[0]}:{server.address[1]}",
        flush=True,
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0

