"""Drive a leader/follower pair of supervised node processes, as the lab server does.

Used by ``encbilat bench realtime`` and by the node tests: :func:`pair_configs` writes
two node configs on loopback, :class:`NodePair` starts ``encbilat node ROLE --config F
--supervised`` twice (the link secret on the first stdin line, JSON lines both ways),
waits for events and heartbeats, collects the records and cleans up;
:func:`wall_times`, :func:`realtime_mask` and :func:`tracking_error_deg` line two node
records up in real (monotonic) time.

Example:
    >>> import tempfile
    >>> cfg = pair_configs(Path(tempfile.mkdtemp()), fresh_group_json(64), duration_s=1.0)
    >>> sorted(cfg), cfg["leader"]["peer"] == cfg["follower"]["local"]
    (['follower', 'leader'], True)
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from encbilat.crypto.group import generate_group
from encbilat.link import new_link_secret, new_session_id
from encbilat.link.ports import free_udp_port
from encbilat.node.process import NodeProcess
from encbilat.node.safety import SafetyState
from encbilat.record import NodeRecord

__all__ = ["ESTOP_CODE", "HOLD_CODE", "RUN_CODE", "NodePair", "NodeProc",
           "fresh_group_json", "pair_configs", "realtime_mask",
           "tracking_error_deg", "wall_times"]

PY = sys.executable
HOLD_CODE = SafetyState.SAFE_HOLD.code
RUN_CODE = SafetyState.RUNNING.code
ESTOP_CODE = SafetyState.ESTOP.code
# Free-motion bounds of the seed (issue 4): ±1° yaw, ±2° pitch.


def fresh_group_json(bits: int = 128) -> dict:
    """A fresh safe-prime group (INSECURE, tests only) as the config's ``{"json": ...}``."""

    return {"json": generate_group(bits).to_json()}


def pair_configs(tmp: Path, group: Any, *, leader_local: str | None = None,
                 follower_local: str | None = None, leader_peer: str | None = None,
                 follower_peer: str | None = None, **common: Any) -> dict[str, dict]:
    """Leader and follower config dicts for one session (secret by pipe).

    Defaults: loopback with fresh ports, encrypted, T = 10 ms, free-motion, 3 s.
    ``*_peer`` override where each node sends (e.g. a proxy's address).
    """
    lp, fp = free_udp_port(), free_udp_port()
    leader_local = leader_local or f"127.0.0.1:{lp}"
    follower_local = follower_local or f"127.0.0.1:{fp}"
    base = {"session_id": new_session_id().hex(), "mode": "encrypted", "group": group,
            "period_s": 0.01, "duration_s": 3.0, "link_secret": "pipe",
            "scenario": "free-motion", "recovery_dir": str(tmp / "recovery")}
    base.update(common)
    return {
        "leader": {**base, "role": "leader", "local": leader_local,
                   "peer": leader_peer or follower_local,
                   "record_path": str(tmp / "leader.npz")},
        "follower": {**base, "role": "follower", "local": follower_local,
                     "peer": follower_peer or leader_local,
                     "record_path": str(tmp / "follower.npz")},
    }


class NodeProc:
    """One supervised node process that keeps its messages to wait on.

    The process itself is a :class:`~encbilat.node.process.NodeProcess` (spawn, secret
    by pipe, reader, stop/kill); this class adds the list of received messages
    (``{"type": "eof"}`` last) and waits on it.
    """

    def __init__(self, cfg: dict, tmp: Path, secret: bytes, *,
                 prefix: Sequence[str] = ()) -> None:
        self.role = cfg["role"]
        path = tmp / f"{self.role}.json"
        path.write_text(json.dumps(cfg))
        self.stderr_path = tmp / f"{self.role}.stderr"
        self.messages: list[dict] = []
        self._cond = threading.Condition()
        self.process = NodeProcess(self.role, path, self.stderr_path, secret,
                                   on_message=self._got, on_eof=self._eof, python=PY,
                                   prefix=prefix, cwd=tmp)
        self.proc = self.process.proc

    def _got(self, msg: dict) -> None:
        with self._cond:
            self.messages.append(msg)
            self._cond.notify_all()

    def _eof(self) -> None:
        self._got({"type": "eof"})

    def send(self, cmd: dict) -> None:
        """Write one command line to the node's stdin."""
        self.process.send(cmd)

    def wait_for(self, pred: Callable[[dict], bool], timeout: float, what: str) -> dict:
        """The first message (already received or coming) for which ``pred`` holds."""
        deadline = time.monotonic() + timeout
        i = 0
        with self._cond:
            while True:
                while i < len(self.messages):
                    msg = self.messages[i]
                    i += 1
                    if pred(msg):
                        return msg
                    if msg.get("type") == "eof":
                        raise AssertionError(f"{self.role} exited before {what}; stderr:\n"
                                             f"{self.stderr()}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"{self.role}: no {what} within {timeout} s; stderr:"
                                         f"\n{self.stderr()}")
                self._cond.wait(left)

    def wait_event(self, kind: str, timeout: float = 15.0) -> dict:
        """Wait for ``{"type": "event", "kind": kind}``."""
        return self.wait_for(lambda m: m.get("type") == "event" and m.get("kind") == kind,
                             timeout, f"event {kind!r}")

    def wait_step(self, step: int, timeout: float = 15.0) -> dict:
        """Wait for a heartbeat at or after loop step ``step``."""
        return self.wait_for(lambda m: m.get("type") == "heartbeat" and m["step"] >= step,
                             timeout, f"heartbeat at step {step}")

    def latest_heartbeat(self, after: float | None = None, timeout: float = 5.0) -> dict:
        """A heartbeat that arrives after this call (fresh link stats and counters)."""
        with self._cond:
            n = len(self.messages)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._cond:
                for msg in self.messages[n:]:
                    if msg.get("type") == "heartbeat":
                        return msg
                self._cond.wait(0.05)
        raise AssertionError(f"{self.role}: no heartbeat within {timeout} s")

    def events(self, kind: str | None = None) -> list[dict]:
        """Events received so far (optionally of one kind)."""
        with self._cond:
            return [m for m in self.messages if m.get("type") == "event"
                    and (kind is None or m.get("kind") == kind)]

    def wait_done(self, timeout: float = 30.0) -> NodeRecord:
        """Wait for the record and exit code 0; returns the node's record."""
        rec = self.wait_for(lambda m: m.get("type") == "record", timeout, "record")
        self.wait_for(lambda m: m.get("type") == "bye", 5.0, "bye")
        rc = self.proc.wait(timeout=10)
        assert rc == 0, f"{self.role} exited with {rc}; stderr:\n{self.stderr()}"
        return NodeRecord.from_npz(rec["path"])

    def stderr(self) -> str:
        """What the node wrote to stderr so far."""
        return self.process.log_tail(4000)

    def close(self) -> None:
        """Stop the process (stop command, then terminate, then kill)."""
        self.process.close()


class NodePair:
    """Leader and follower processes of one session; a context manager that cleans up."""

    def __init__(self, cfgs: dict[str, dict], tmp: Path, *,
                 prefixes: dict[str, Sequence[str]] | None = None) -> None:
        self.secret = new_link_secret()
        self.cfgs = cfgs
        prefixes = prefixes or {}
        self.leader = NodeProc(cfgs["leader"], tmp, self.secret,
                               prefix=prefixes.get("leader", ()))
        try:
            self.follower = NodeProc(cfgs["follower"], tmp, self.secret,
                                     prefix=prefixes.get("follower", ()))
        except BaseException:
            self.leader.close()
            raise

    def __enter__(self) -> NodePair:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def nodes(self) -> tuple[NodeProc, NodeProc]:
        """(leader, follower)."""
        return self.leader, self.follower

    def send_both(self, cmd: dict) -> None:
        """Send a command to both nodes."""
        self.leader.send(cmd)
        self.follower.send(cmd)

    def wait_done(self, timeout: float = 30.0) -> tuple[NodeRecord, NodeRecord]:
        """Both records, after both exited cleanly."""
        return self.leader.wait_done(timeout), self.follower.wait_done(timeout)

    def close(self) -> None:
        """Stop both processes."""
        self.follower.close()
        self.leader.close()


def wall_times(rec: NodeRecord) -> np.ndarray:
    """Monotonic start time of every recorded step (s), from the record's meta."""
    meta = rec.meta
    T = float(meta["config"]["period_s"])
    pre = int(meta["preroll_steps"])
    return float(meta["t0_monotonic"]) + (np.asarray(rec["step"], dtype=float) + pre) * T


def tracking_error_deg(leader: NodeRecord, follower: NodeRecord,
                       mask: np.ndarray | None = None) -> dict[str, float]:
    """Max |θ_l − θ_f| per joint in degrees, aligned in real (monotonic) time.

    The follower's angle at each of its steps is compared with the leader's angle
    interpolated at the same instant (the two processes start their loops at
    different times, so aligning by step number would add the start offset).
    ``mask`` selects follower steps.
    """
    tl, tf = wall_times(leader), wall_times(follower)
    inside = (tf >= tl[0]) & (tf <= tl[-1])
    if mask is not None:
        inside &= mask
    out = {}
    for ax in follower.joints:
        lf = np.interp(tf[inside], tl, leader[f"theta_{ax}"])
        out[ax] = float(np.degrees(np.abs(lf - follower[f"theta_{ax}"][inside])).max())
    return out


def realtime_mask(leader: NodeRecord, follower: NodeRecord, settle_s: float = 0.5
                  ) -> np.ndarray:
    """Follower steps not within ``settle_s`` after a deadline miss of either node.

    On this shared VM the hypervisor sometimes takes both vCPUs away for ~100 ms
    (steal time); a step that missed its deadline is recorded as such, and tracking
    is judged on the steps that ran in real time (plus a settling window).
    """
    tf = wall_times(follower)
    bad = np.concatenate([wall_times(r)[np.asarray(r["deadline_miss"]) > 0]
                          for r in (leader, follower)])
    ok = np.ones(tf.shape, dtype=bool)
    for t in bad:
        ok &= ~((tf >= t - 0.02) & (tf <= t + settle_s))
    return ok
