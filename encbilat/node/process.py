"""One supervised ``encbilat node`` process: the supervisor the lab server and the bench share.

:class:`NodeProcess` spawns ``python -m encbilat.cli node ROLE --config FILE --supervised``
(optionally behind a command prefix such as ``ip netns exec NS``), hands it the link
secret as its first stdin line (never on disk), reads its JSON-lines messages on a
thread and passes each one to a handler, marks it *ready* once it sent a message that
only a built node sends (it takes commands from then on), watches the child and calls
an exit handler the moment it exits, and stops it in steps (``stop`` command, SIGTERM,
SIGKILL). The node's stderr goes to an owner-only log file whose tail explains an exit.

The two users differ only in what they do with the messages: the server
(:mod:`server.nodes`) merges telemetry into the run, the bench and tests
(:mod:`encbilat.node.pair`) keep a list to wait on.

Usage: ``p = NodeProcess("leader", cfg_path, log_path, secret, on_message=handle)``,
then ``p.wait_ready(30)``, ``p.send({"cmd": "rotate"})``, ``p.stop()`` (the exit status).

Example:
    >>> describe_exit(0), describe_exit(-9)
    ('exit code 0', 'killed by signal 9')
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["READY_TYPES", "NodeProcess", "describe_exit"]

# A node sends these only once it is built and acts on supervisor commands.
READY_TYPES = frozenset({"keys", "event", "heartbeat", "samples"})

MessageHandler = Callable[[dict[str, Any]], None]
ExitHandler = Callable[[int], None]


def describe_exit(rc: int) -> str:
    """``"exit code N"`` or ``"killed by signal N"`` for a child's return code."""
    return f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"


class NodeProcess:
    """One supervised node process (see the module docstring).

    Args:
        role: ``"leader"`` or ``"follower"``.
        config_path: the node's JSON config (holds no secret).
        log_path: where the node's stderr goes (created owner-only, truncated).
        secret: the 32-byte link secret, sent as the first stdin line.
        on_message: called on the reader thread with every message (a dict); a line
            that is not a JSON object arrives as ``{"type": "garbage", "line": ...}``.
        on_eof: called on the reader thread once the node's stdout closed (after the
            last message).
        on_exit: called on a watcher thread with the return code as soon as the node
            exits.
        python: the interpreter that runs the node.
        prefix: argv put in front (e.g. ``["ip", "netns", "exec", "ns"]``).
        cwd: the node's working directory.
        new_session: start the node in its own session (a signal to the supervisor's
            process group does not reach it; the supervisor stops it itself).
    """

    def __init__(self, role: str, config_path: Path, log_path: Path, secret: bytes, *,
                 on_message: MessageHandler | None = None,
                 on_eof: Callable[[], None] | None = None,
                 on_exit: ExitHandler | None = None, python: str | None = None,
                 prefix: Sequence[str] = (), cwd: Path | None = None,
                 new_session: bool = False) -> None:
        self.role = role
        self.config_path = Path(config_path)
        self.log_path = Path(log_path)
        self.ready = threading.Event()
        self._on_message = on_message
        self._on_eof = on_eof
        self._on_exit = on_exit
        self._send_lock = threading.Lock()
        argv = [*prefix, python or sys.executable, "-m", "encbilat.cli", "node", role,
                "--config", str(self.config_path), "--supervised"]
        fd = os.open(self.log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as err:
            self.proc = subprocess.Popen(  # noqa: S603 - our own interpreter and module
                argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True,
                bufsize=1, cwd=str(cwd) if cwd is not None else None,
                start_new_session=new_session)
        # The secret goes first, before anything can read the node's output.
        self.send({"cmd": "link_secret", "hex": secret.hex()})
        self.reader = threading.Thread(target=self._read, daemon=True,
                                       name=f"node-{role}-reader")
        self.watcher = threading.Thread(target=self._watch, daemon=True,
                                        name=f"node-{role}-exit")
        self.reader.start()
        self.watcher.start()

    # ---------------------------------------------------------------- I/O
    def _read(self) -> None:
        assert self.proc.stdout is not None
        try:
            for line in self.proc.stdout:
                try:
                    msg = json.loads(line)
                except json.JSONDecodeError:
                    msg = None
                if not isinstance(msg, dict):
                    msg = {"type": "garbage", "line": line}
                if msg.get("type") in READY_TYPES:
                    self.ready.set()
                if self._on_message is not None:
                    self._on_message(msg)
        except (OSError, ValueError):  # stdout closed under us by close()
            pass
        finally:
            if self._on_eof is not None:
                self._on_eof()

    def _watch(self) -> None:
        rc = self.proc.wait()
        if self._on_exit is not None:
            self._on_exit(rc)

    def send(self, cmd: dict[str, Any]) -> bool:
        """Write one command line to the node's stdin; False if the node is gone."""
        with self._send_lock:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.write(json.dumps(cmd) + "\n")
                self.proc.stdin.flush()
                return True
            except (OSError, ValueError, AssertionError):
                return False

    # ---------------------------------------------------------------- state
    @property
    def pid(self) -> int:
        """The child's process id."""
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        """The exit status (negative: killed by that signal), None while running."""
        return self.proc.poll()

    def alive(self) -> bool:
        """True while the child runs."""
        return self.proc.poll() is None

    def wait_ready(self, timeout: float) -> bool:
        """Wait until the node takes commands; False if it exited or ``timeout`` passed."""
        step = 0.05
        left = timeout
        while not self.ready.wait(min(step, max(left, 0.0))):
            left -= step
            if self.proc.poll() is not None or left <= 0:
                return self.ready.is_set()
        return True

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the exit status (raises ``subprocess.TimeoutExpired``)."""
        return self.proc.wait(timeout)

    def log_tail(self, n: int = 4000) -> str:
        """The last ``n`` characters the node wrote to stderr."""
        try:
            return self.log_path.read_text(errors="replace")[-n:].strip()
        except OSError:
            return ""

    # ---------------------------------------------------------------- ending
    def kill(self) -> None:
        """SIGKILL the child now (its arm loses current with the process)."""
        with contextlib.suppress(OSError):
            self.proc.kill()

    def stop(self, timeout: float = 3.0, *, command: bool = True) -> int:
        """Stop the node: ``stop`` command, then SIGTERM, then SIGKILL; the exit status.

        Each step gets ``timeout`` seconds. ``command=False`` skips the stop command
        (when it was sent already).
        """
        if self.proc.poll() is None:
            if command:
                self.send({"cmd": "stop"})
            for escalate in (None, self.proc.terminate, self.proc.kill):
                if escalate is not None:
                    with contextlib.suppress(OSError):
                        escalate()
                try:
                    self.proc.wait(timeout=timeout)
                    break
                except subprocess.TimeoutExpired:
                    continue
        return self.proc.wait()

    def close(self, timeout: float = 3.0) -> None:
        """Stop the node (see :meth:`stop`) and release its pipes and threads."""
        self.stop(timeout)
        with contextlib.suppress(OSError, ValueError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        self.reader.join(timeout=2)
        self.watcher.join(timeout=2)
        with contextlib.suppress(OSError, ValueError):
            if self.proc.stdout is not None:
                self.proc.stdout.close()
