"""The local channel between a node and its supervisor (the lab server).

The supervisor spawns a node with pipes: it writes **commands** to the node's stdin
and reads **messages** from its stdout, one JSON object per line.

Commands (supervisor → node)::

    {"cmd": "link_secret", "hex": "<64 hex digits>"}   first line when the secret comes by pipe
    {"cmd": "estop"} | {"cmd": "resume"} | {"cmd": "stop"} | {"cmd": "rotate"}
    {"cmd": "target", "theta": [<rad>, ...]}           interactive operator (leader): one
                                                       angle per joint of the arm, in order

Messages (node → supervisor)::

    {"type": "hello", "role": ..., "pid": ...}
    {"type": "keys", "epoch": ..., "fingerprint": ..., "group": ...}   never a secret
    {"type": "samples", "rows": [[...], ...], "columns": [...]}        batched telemetry
    {"type": "event", "step": ..., "kind": ..., "detail": ...}
    {"type": "heartbeat", "step": ..., "state": ...}
    {"type": "record", "path": "<npz file>"}                           the complete record
    {"type": "bye", "reason": ...}

Writing never blocks the control loop: messages go into a bounded queue drained by a
writer thread; when the queue is full, telemetry batches are dropped and counted (the
complete in-memory record still reaches the supervisor at the end). A closed pipe
(supervisor gone) is reported through :attr:`SupervisorChannel.lost`.
"""

from __future__ import annotations

import json
import math
import queue
import threading
from collections.abc import Callable, Sequence
from typing import IO, Any

from encbilat.errors import ConfigError

__all__ = ["SupervisorChannel", "parse_target", "target_vector"]


def target_vector(theta: Any, joints: Sequence[str]) -> list[float]:
    """The interactive target ``theta`` checked against an arm's joints: one finite
    angle (rad) per joint, in order.

    Raises:
        ConfigError: not a list of ``len(joints)`` finite numbers (the message says
            what was expected).

    Examples:
        >>> target_vector([0.1, 0.7], ("yaw", "pitch"))
        [0.1, 0.7]
        >>> try:
        ...     target_vector([0.1], ("yaw", "pitch"))
        ... except ConfigError as exc:
        ...     print(exc)
        target theta: expected 2 finite angles in rad (yaw, pitch), got [0.1]
    """
    want = f"{len(joints)} finite angles in rad ({', '.join(joints)})"
    if isinstance(theta, str | bytes | dict) or not isinstance(theta, Sequence):
        raise ConfigError(f"target theta: expected {want}, got {theta!r}")
    out: list[float] = []
    for v in theta:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"target theta: expected {want}, got {list(theta)!r}")
        out.append(float(v))
    if len(out) != len(joints):
        raise ConfigError(f"target theta: expected {want}, got {out!r}")
    return out


def parse_target(cmd: Any, joints: Sequence[str]) -> list[float]:
    """The angles of a ``{"cmd": "target", "theta": [...]}`` command (validated by
    :func:`target_vector`).

    Raises:
        ConfigError: no ``theta`` list, or not one finite angle per joint.
    """
    if not isinstance(cmd, dict) or "theta" not in cmd:
        raise ConfigError(f"target command: expected {{\"cmd\": \"target\", \"theta\": "
                          f"[one angle per joint: {', '.join(joints)}]}}, got {cmd!r}")
    return target_vector(cmd["theta"], joints)

_MAX_LINE = 1 << 16


class SupervisorChannel:
    """Non-blocking JSON-lines channel over a pair of pipes.

    Parameters
    ----------
    inp, out : text streams
        The node's stdin and stdout (or any pair of text streams in tests).
    on_command : callable
        Called from the reader thread with each valid command dict.
    maxsize : int
        Bound of the outgoing queue (messages).
    """

    def __init__(self, inp: IO[str] | None, out: IO[str] | None,
                 on_command: Callable[[dict[str, Any]], None], *, maxsize: int = 256) -> None:
        self._inp = inp
        self._out = out
        self._on_command = on_command
        self._q: queue.Queue[dict[str, Any] | None] = queue.Queue(maxsize=maxsize)
        self.dropped = 0
        self.bad_commands = 0
        self.lost = threading.Event()
        self._threads: list[threading.Thread] = []
        if out is not None:
            self._threads.append(threading.Thread(target=self._writer, daemon=True,
                                                  name="supervisor-writer"))
        if inp is not None:
            self._threads.append(threading.Thread(target=self._reader, daemon=True,
                                                  name="supervisor-reader"))
        for t in self._threads:
            t.start()

    def send(self, message: dict[str, Any], *, droppable: bool = False) -> None:
        """Queue a message; drops (and counts) droppable ones when the queue is full."""
        if self._out is None or self.lost.is_set():
            return
        try:
            # Telemetry may be dropped; events and the record hand-over wait for room.
            self._q.put(message, block=not droppable, timeout=None if droppable else 10.0)
        except queue.Full:
            self.dropped += 1

    def _writer(self) -> None:
        assert self._out is not None
        while True:
            msg = self._q.get()
            if msg is None:
                return
            try:
                self._out.write(json.dumps(msg, separators=(",", ":")) + "\n")
                self._out.flush()
            except (BrokenPipeError, OSError, ValueError):
                self.lost.set()
                return

    def _reader(self) -> None:
        assert self._inp is not None
        try:
            for line in self._inp:
                if len(line) > _MAX_LINE:
                    self.bad_commands += 1
                    continue
                try:
                    cmd = json.loads(line)
                except json.JSONDecodeError:
                    self.bad_commands += 1
                    continue
                if not isinstance(cmd, dict) or not isinstance(cmd.get("cmd"), str):
                    self.bad_commands += 1
                    continue
                self._on_command(cmd)
        except (OSError, ValueError):
            pass
        self.lost.set()  # EOF: the supervisor is gone

    def close(self, timeout: float = 2.0) -> None:
        """Flush queued messages and stop the writer thread."""
        if self._out is not None and not self.lost.is_set():
            try:
                self._q.put(None, timeout=timeout)
            except queue.Full:
                pass
            for t in self._threads:
                if t.name == "supervisor-writer":
                    t.join(timeout)
