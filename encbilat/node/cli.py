"""``encbilat node leader|follower --config FILE``: run one side in real time.

Everything is validated before the arm is enabled: the config file, the group, the
link secret (a 0600 file, or the first line of stdin with ``--supervised`` and
``"link_secret": "pipe"``), the peer address and the arm driver. Exit codes: 0 trial
completed, 2 configuration error, 3 the trial could not run (no peer, driver fault).

With ``--supervised`` the node speaks the JSON-lines channel of
:mod:`encbilat.node.channel` on stdin/stdout; otherwise it prints a summary.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from encbilat.crypto import Group, get_group
from encbilat.errors import ConfigError, EncbilatError
from encbilat.link import UdpTransport, load_link_secret
from encbilat.node.channel import SupervisorChannel
from encbilat.node.config import NodeConfig
from encbilat.node.loop import RealtimeNode
from encbilat.node.plant import SceneSource, make_driver, make_side_setup

__all__ = ["main", "prepare_node"]


def _resolve_group(spec: Any) -> Any:

    if isinstance(spec, dict):
        return Group.from_json(spec["json"])
    try:
        return get_group(spec)
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"unknown group {spec!r}: {exc}") from None


def prepare_node(config: Any, *, link_secret: bytes, scenes: SceneSource, channel: Any = None,
                 transport: Any = None, arm: Any = None) -> Any:
    """Build a :class:`~encbilat.node.loop.RealtimeNode` from a validated config.

    Resolves the group (refusing a ``safe-N`` name: both nodes must share one fresh
    group, so pass it as ``{"json": ...}``), opens the UDP transport and the arm
    driver. Raises ConfigError/DriverError before anything is enabled. ``scenes``: the
    scenario layer (presets, f̂, simulated arms).
    """

    group = None
    if config.mode == "encrypted":
        if isinstance(config.group, str) and config.group.startswith("safe-"):
            raise ConfigError(
                f"group {config.group!r} names a fresh prime, which the two nodes would not "
                "share; generate one ('encbilat group generate --bits 128 --out g.json') and "
                "pass it as \"group\": {\"json\": <contents>}")
        group = _resolve_group(config.group)
    setup = make_side_setup(config, scenes)
    if arm is None:
        arm = make_driver(config, scenes)
    if transport is None:
        transport = UdpTransport(local=config.local, peer=config.peer)
    return RealtimeNode(config, link_secret=link_secret, transport=transport, arm=arm,
                        setup=setup, channel=channel, group=group)


def main(argv: Sequence[str] | None = None, *, scenes: SceneSource) -> int:
    """Run ``encbilat node``; returns the exit code.

    ``scenes`` is the scenario layer (``encbilat node`` passes
    :data:`encbilat.trial.nodescene.TRIAL_SCENES`).
    """

    p = argparse.ArgumentParser(prog="encbilat node",
                                description="Run the leader or follower node in real time.")
    p.add_argument("role", choices=("leader", "follower"))
    p.add_argument("--config", required=True, type=Path, help="node config JSON file")
    p.add_argument("--supervised", action="store_true",
                   help="talk JSON lines with a supervisor on stdin/stdout")
    args = p.parse_args(argv)
    # Records, recovery files and logs are owner-only (other local users must not read
    # a trial's signals).
    os.umask(0o077)

    raw = args.config
    config = NodeConfig.load(raw)
    if config.role != args.role:
        raise ConfigError(f"{raw} configures the {config.role}, but the command line says "
                          f"{args.role}")
    if config.link_secret_pipe:
        if not args.supervised:
            raise ConfigError("\"link_secret\": \"pipe\" needs --supervised (the secret is "
                              "the first line on stdin)")
        line = sys.stdin.readline()
        try:
            msg = json.loads(line)
            secret = bytes.fromhex(msg["hex"]) if msg.get("cmd") == "link_secret" else b""
        except (ValueError, KeyError, TypeError, AttributeError):
            secret = b""
        if len(secret) != 32:
            raise ConfigError("the first stdin line must be {\"cmd\": \"link_secret\", "
                              "\"hex\": <64 hex digits>}")
    elif config.link_secret_file is not None:
        secret = load_link_secret(config.link_secret_file)
    else:
        raise ConfigError("link_secret_file: the config names no link secret file "
                          "(or run --supervised and pass it on stdin)")

    node_ref: list[Any] = []
    early: list[dict] = []
    lock = threading.Lock()

    def on_command(cmd: dict) -> None:
        # Commands can arrive before the node exists (an e-stop right at start-up):
        # keep them and hand them over once it does, never drop them.
        with lock:
            if not node_ref:
                early.append(cmd)
                return
        node_ref[0].command(cmd)

    channel = None
    if args.supervised:
        channel = SupervisorChannel(sys.stdin, sys.stdout, on_command)
        channel.send({"type": "hello", "role": config.role, "pid": os.getpid()})
    node = prepare_node(config, link_secret=secret, scenes=scenes, channel=channel)
    with lock:
        node_ref.append(node)
        queued, early[:] = list(early), []
    for cmd in queued:
        node.command(cmd)

    def on_signal(signum: int, _frame: Any) -> None:
        node.command({"cmd": "stop"})

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        node.handshake()
        result = node.run()
    except EncbilatError as exc:
        if channel is not None:
            channel.send({"type": "bye", "reason": f"error: {exc}"})
            channel.close()
        print(f"encbilat node {config.role}: {exc}", file=sys.stderr)
        return 3
    meta = {"role": result.role, "events": result.events, "link": result.link,
            "counters": result.counters, "keys": result.keys, "config": {
                "mode": config.mode, "period_s": config.period_s, "scenario": config.scenario,
                "session_id": config.session_id.hex(),
                "local": list(config.local), "peer": list(config.peer)}, **result.extra}
    lost = channel is not None and channel.lost.is_set()
    if config.record_path is not None and not lost:
        path = config.record_path
    else:
        name = (f"run-{config.run_id}-{config.role}.npz" if config.run_id is not None
                else f"session-{config.session_id.hex()}-{config.role}.npz")
        path = config.recovery_dir / name
    path.parent.mkdir(parents=True, exist_ok=True)
    result.record.meta.update(meta)
    tmp = path.with_name(path.name + ".tmp.npz")
    result.record.to_npz(tmp)
    os.replace(tmp, path)  # atomic: a reader never sees half a record
    if channel is not None:
        channel.send({"type": "record", "path": str(path)})
        channel.send({"type": "bye", "reason": result.extra.get("stop_reason", "")})
        channel.close()
    else:
        misses = result.counters.get("deadline_misses", 0)
        print(json.dumps({"role": result.role, "steps": len(result.record),
                          "deadline_misses": misses, "link": result.link,
                          "record": str(path)}))
    return 0

