"""The real-time backend: spawn, configure, watch and collect the two node processes.

The server is never in the control path. For a real-time trial this module

1. draws a fresh session id and 32-byte link secret (``secrets``), and for a ``safe-N``
   group one fresh prime shared by both nodes;
2. writes each node's JSON config (no secret in it) and spawns
   ``encbilat node ROLE --config FILE --supervised``; the link secret goes over the
   node's stdin pipe, never to disk;
3. reads each node's JSON-lines messages (:mod:`encbilat.node.channel`): each node's
   telemetry rows are kept by step and every step both nodes reported is merged into
   the trial record's columns and stored at once, whatever order it completes in (a
   step one node skipped or whose batch was dropped never holds up later ones: such
   rows wait at most ``_PENDING_S`` and the hand-over fills them); the latest rows
   feed the live WebSocket; events and public-key fingerprints go to the run's events
   and keys tables;
4. forwards operator commands (stop, e-stop, resume, rotate, interactive target);
5. when both nodes exit, loads their complete records (the hand-over) and merges them
   into the run keyed by step (:func:`server.crud.merge_samples`: only steps not
   stored yet), computes the metrics from the records and the nodes' own counters
   and finishes the run.

If ONE node dies (killed, crashed), the survivor goes to safe hold on its watchdog; the
backend notices the exit at once, marks the run ``failed`` with the reason, tells the
live feed, stops the survivor and stores its complete record (the dead side's columns
are NaN after its last reported step).

If the server dies, the nodes see their stdin close, go to SAFE_HOLD, stop after
0.5 s and write ``run-<id>-<role>.npz`` recovery files into the (absolute)
``recovery_dir`` setting; :func:`merge_node_recovery` (called at the next start, before
the generic importer) merges each pair into ``run-<id>.npz`` in the trial record's
columns.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from encbilat.crypto import generate_group
from encbilat.link import new_link_secret, new_session_id
from encbilat.link.ports import free_udp_port
from encbilat.node.channel import target_vector
from encbilat.node.process import NodeProcess, describe_exit
from encbilat.node.safety import SafetyState
from encbilat.plant.presets import resolve_arm
from encbilat.record import NodeRecord, TrialRecord
from encbilat.trial import TrialConfig
from encbilat.trial.metrics import compute_metrics
from encbilat.trial.runner import build_scene
from server.realtime import RealtimeSink, RealtimeUnavailable

__all__ = ["NodeBackend", "merge_node_recovery"]

log = logging.getLogger("encbilat.server.nodes")

ROLES = ("leader", "follower")
_LIVE_PERIOD_S = 1 / 50  # the nodes send telemetry batches at 50 Hz; publish each
_PENDING_S = 2.0  # a step only one node reported waits this long for the other's row


def scene_block(config: dict[str, Any]) -> tuple[Any, str, dict[str, Any] | None]:
    """The follower's block of a run's scenario: ``(block or None, axis, meta)``.

    The node's simulated arm is built from the same scenario, overrides and seed, so
    contact derived from the recorded angle is the contact the arm felt.
    """
    try:

        sc = TrialConfig(scenario=config.get("scenario", "free-motion"), mode="plain",
                         overrides=dict(config.get("overrides") or {})).resolved_scenario()
        block = build_scene(sc, seed=int(config.get("seed", 0) or 0)).block
    except Exception:  # a scenario the library does not know: no contact columns
        log.warning("no scene for scenario %r: contact is not derived", config.get("scenario"))
        return None, "yaw", None
    if block is None:
        return None, str(sc.block_axis or "yaw"), None
    return block, str(sc.block_axis), {"axis": sc.block_axis,
                                       "theta_contact": block.theta_contact,
                                       "stiffness": block.stiffness,
                                       "direction": block.direction}


def _records_to_trial(leader: Any, follower: Any, block: Any = None,
                      block_axis: str = "yaw", meta: dict[str, Any] | None = None) -> Any:

    return TrialRecord.from_nodes(leader, follower, meta=meta, block=block,
                                  block_axis=block_axis)


def _node_record(role: str, columns: list[str], rows: list[list[float]]) -> Any:

    arr = np.array(rows, dtype=np.float64) if rows else np.zeros((0, len(columns)))
    return NodeRecord(role, {c: arr[:, i] for i, c in enumerate(columns)})


def _trial_array(rec: Any) -> tuple[list[str], np.ndarray]:
    cols = list(rec.columns)
    data = np.column_stack([np.asarray(rec[c], dtype=np.float64) for c in cols]) \
        if len(rec) else np.zeros((0, len(cols)))
    return cols, data


class _Node:
    """One spawned node process and what it reported."""

    def __init__(self, role: str, log_path: Path) -> None:
        self.role = role
        self.log_path = log_path
        self.process: NodeProcess | None = None  # set right after the spawn
        self.rows: dict[int, list[float]] = {}  # reported, not merged yet
        self.latest: list[float] | None = None  # newest row (the live feed)
        self.top = -1  # newest step reported
        self.columns: list[str] | None = None
        self.record_path: str | None = None
        self.key: dict[str, Any] | None = None
        self.state = "starting"
        self.link: dict[str, int] = {}
        self.bye: str | None = None
        self.misses = 0
        self.telemetry_wall: float | None = None  # node's clock when it sent its last batch
        self.expected_record: Path | None = None
        self.lock = threading.Lock()

    @property
    def sup(self) -> NodeProcess:
        """The process supervisor (present once spawned)."""
        assert self.process is not None
        return self.process

    @property
    def proc(self) -> subprocess.Popen:
        """The child process."""
        return self.sup.proc

    def send(self, cmd: dict[str, Any]) -> bool:
        """One command line to the node; False if it is gone."""
        return self.sup.send(cmd)


class NodeBackend:
    """:class:`~server.realtime.RealtimeBackend` running ``encbilat node`` processes.

    Args:
        work_dir: per-run configs, logs and hand-over records go to ``work_dir/run-<id>``.
        recovery_dir: where nodes write recovery files if the server is gone.
        python: the interpreter that runs the nodes (default: this one).
        host: loopback address the two nodes use for their UDP link.
        realtime_priority: SCHED_FIFO priority of the nodes' step loops (None: normal).
    """

    def __init__(self, work_dir: Path, recovery_dir: Path, *, python: str | None = None,
                 host: str = "127.0.0.1", realtime_priority: int | None = None) -> None:
        self.realtime_priority = realtime_priority
        self.work_dir = Path(work_dir)
        self.recovery_dir = Path(recovery_dir)
        self.python = python or sys.executable
        self.ready_timeout_s = 30.0
        self.host = host
        self._lock = threading.Lock()
        self._run_id: int | None = None
        self._nodes: dict[str, _Node] = {}
        self._sink: RealtimeSink | None = None
        self._stored: set[int] = set()  # steps handed to storage (merged, both sides)
        self._store_lock = threading.Lock()
        self._block: Any = None
        self._block_axis = "yaw"
        self._block_meta: dict[str, Any] | None = None
        self._failure: str | None = None
        self._failed_at: float | None = None
        self._period = 0.01
        self._keys: dict[str, dict[str, Any]] = {}
        self._stop_reason: str | None = None
        self._config: dict[str, Any] = {}
        self._last_live = 0.0
        self._idle = threading.Event()
        self._idle.set()

    # ---------------------------------------------------------------- lifecycle
    def start(self, run_id: int, config: dict[str, Any], sink: RealtimeSink) -> None:
        """Spawn both nodes and hand them their configs and the link secret."""

        with self._lock:
            if self._run_id is not None:
                raise RealtimeUnavailable(f"real-time run {self._run_id} is still active")
            self._run_id = run_id
            self._idle.clear()
        try:
            self._spawn(run_id, config, sink, new_session_id(), new_link_secret())
        except BaseException:
            with self._lock:
                self._run_id = None
            self._kill_all()
            self._idle.set()
            raise
        self._wait_ready(self.ready_timeout_s)

    def _wait_ready(self, timeout: float) -> bool:
        """Wait until both nodes take commands (their handshake began) or one exited.

        A node acts on supervisor commands (stop, e-stop, rotate, target) only once it
        is built, so :meth:`start` returns after that; a node that dies meanwhile is
        reported by the watcher (the run fails with the node's log tail).
        """
        deadline = time.monotonic() + timeout
        for node in list(self._nodes.values()):
            if not node.sup.wait_ready(max(0.0, deadline - time.monotonic())):
                log.warning("node %s not ready (exit code %s)", node.role,
                            node.sup.returncode)
                return False
        return True

    def _spawn(self, run_id: int, config: dict[str, Any], sink: RealtimeSink,
               session_id: bytes, secret: bytes) -> None:

        run_dir = self.work_dir / f"run-{run_id}"
        run_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(run_dir, 0o700)  # owner-only whatever the umask (configs, logs, records)
        mode = config.get("mode", "encrypted")
        group: Any = config.get("group", "ffdhe2048")
        if mode == "encrypted" and isinstance(group, str) and group.startswith("safe-"):
            group = {"json": generate_group(int(group.split("-", 1)[1])).to_json()}
        period = float(config.get("period_s") or 0.01)
        duration = config.get("duration_s")
        ports = {r: free_udp_port(self.host) for r in ROLES}
        self._sink = sink
        self._config = dict(config)
        self._stored = set()
        self._stop_reason = None
        self._failure = None
        self._failed_at = None
        self._period = period
        self._keys = {}
        self._block, self._block_axis, self._block_meta = scene_block(config)
        overrides = dict(config.get("overrides") or {})
        if config.get("trajectory_csv"):
            # The run's validated trajectory: a private copy in the run's 0700 dir.
            csv_path = run_dir / "trajectory.csv"
            with os.fdopen(os.open(csv_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600),
                           "w") as fh:
                fh.write(str(config["trajectory_csv"]))
            overrides["csv_path"] = str(csv_path)
        nodes: dict[str, _Node] = {}
        self._nodes = nodes  # filled as they spawn: a node's handlers may run at once
        for role in ROLES:
            peer = "follower" if role == "leader" else "leader"
            node_cfg = {
                "role": role, "session_id": session_id.hex(), "mode": mode, "group": group,
                "period_s": period, "duration_s": duration,
                "local": f"{self.host}:{ports[role]}", "peer": f"{self.host}:{ports[peer]}",
                "link_secret": "pipe", "driver": {"kind": "sim"},
                "scenario": config.get("scenario", "free-motion"),
                "overrides": overrides, "seed": int(config.get("seed", 0)),
                "gamma_c": float(config.get("gamma_c") or 1e16),
                "gamma_p": float(config.get("gamma_p") or 1e16),
                "f_model": config.get("f_model") or "identified",
                "arm": config.get("arm") or "seed",
                "record_path": str(run_dir / f"{role}.npz"),
                "recovery_dir": str(self.recovery_dir), "run_id": run_id,
                # SCHED_FIFO where permitted (the node falls back and says so otherwise):
                # the API's own work must not delay a control period.
                "realtime_priority": self.realtime_priority,
            }
            if config.get("rotate_every_s"):
                node_cfg["rotate_every_s"] = float(config["rotate_every_s"])
            path = run_dir / f"{role}.json"
            with os.fdopen(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600),
                           "w") as fh:
                fh.write(json.dumps(node_cfg, indent=2))
            node = _Node(role, run_dir / f"{role}.log")
            node.expected_record = run_dir / f"{role}.npz"
            nodes[role] = node
            node.process = NodeProcess(
                role, path, node.log_path, secret, python=self.python, new_session=True,
                on_message=lambda msg, n=node: self._dispatch(n, msg),
                on_exit=lambda rc, n=node: self._wait_node(n, rc))
        threading.Thread(target=self._watch, args=(run_id,), daemon=True,
                         name="node-watch").start()

    def _kill_all(self) -> None:
        for node in self._nodes.values():
            if node.process is not None:
                node.process.kill()

    # ---------------------------------------------------------------- node output
    def _dispatch(self, node: _Node, msg: dict[str, Any]) -> None:
        """One message from a node's reader thread (lines that are not JSON are dropped)."""
        if msg.get("type") == "garbage":
            return
        try:
            self._handle(node, msg)
        except Exception:  # a bad message must not kill the reader
            log.exception("node %s: message %s failed", node.role, msg.get("type"))

    def _handle(self, node: _Node, msg: dict[str, Any]) -> None:
        sink = self._sink
        kind = msg.get("type")
        if kind == "samples":
            cols = msg.get("columns") or []
            with node.lock:
                node.columns = list(cols)
                wall = msg.get("wall_time")
                if isinstance(wall, int | float):
                    node.telemetry_wall = float(wall)
                miss_ix = node.columns.index("deadline_miss") \
                    if "deadline_miss" in node.columns else None
                for row in msg.get("rows") or []:
                    step = int(row[0])
                    if step in self._stored or step in node.rows:
                        continue  # already stored, or a duplicate
                    node.rows[step] = row
                    if step > node.top:
                        node.top, node.latest = step, row
                    if miss_ix is not None and row[miss_ix]:
                        node.misses += 1
            self._store_ready()
        elif kind == "event" and sink is not None:
            # The node's name goes into the stored detail (the events table has no
            # node column): the fault summary then says which side held or faulted.
            det = msg.get("detail")
            det = {"node": node.role, **det} if isinstance(det, dict) else \
                {"node": node.role, "reason": det}
            sink.event({"step": msg.get("step"), "kind": msg.get("kind"), "detail": det})
        elif kind == "keys" and sink is not None:
            info = {"node": node.role, "epoch": int(msg["epoch"]), "group": str(msg["group"]),
                    "fingerprint": str(msg["fingerprint"]), "created": time.time()}
            self._keys[node.role] = info
            sink.key(node=node.role, epoch=info["epoch"], group=info["group"],
                     fingerprint=info["fingerprint"])
        elif kind == "heartbeat":
            node.state = str(msg.get("state", node.state))
            node.link = dict(msg.get("link") or {})
        elif kind == "record":
            node.record_path = str(msg.get("path"))
        elif kind == "bye":
            node.bye = str(msg.get("reason"))

    def _merge(self, leader: Any, follower: Any) -> Any:
        """The trial record of two node records (contact derived from this run's block)."""
        meta = {"block": self._block_meta} if self._block_meta else None
        return _records_to_trial(leader, follower, self._block, self._block_axis, meta)

    def _store_ready(self) -> None:
        """Store every step both nodes reported, now; drop rows that wait too long.

        A step only one node reported (the other skipped that period, or its telemetry
        batch was dropped) never blocks the steps after it; its row is kept for
        ``_PENDING_S`` and then left to the hand-over, which fills the gap at the end.
        """
        sink = self._sink
        if sink is None:
            return
        with self._store_lock:
            lead, foll = self._nodes.get("leader"), self._nodes.get("follower")
            if lead is None or foll is None or lead.columns is None or foll.columns is None:
                return
            with lead.lock, foll.lock:
                steps = sorted(lead.rows.keys() & foll.rows.keys())
                lrows = [lead.rows.pop(k) for k in steps]
                frows = [foll.rows.pop(k) for k in steps]
                horizon = max(1, round(_PENDING_S / self._period))
                for mine, other in ((lead, foll), (foll, lead)):
                    for k in [k for k in mine.rows if k < other.top - horizon]:
                        del mine.rows[k]
                live_rows = (lead.latest, foll.latest)
                lcols, fcols = list(lead.columns), list(foll.columns)
            if steps:
                rec = self._merge(_node_record("leader", lcols, lrows),
                                  _node_record("follower", fcols, frows))
                cols, data = _trial_array(rec)
                sink.samples(cols, data)
                self._stored.update(steps)
            now = time.monotonic()
            if live_rows[0] is not None and live_rows[1] is not None and \
                    now - self._last_live >= _LIVE_PERIOD_S:
                self._last_live = now
                sink.state(self._live_state(lcols, live_rows[0], live_rows[1]))

    def _live_state(self, cols: list[str], lrow: list[float], frow: list[float]
                    ) -> dict[str, Any]:
        ix = {c: i for i, c in enumerate(cols)}

        def get(row: list[float], c: str) -> float | None:
            v = row[ix[c]] if c in ix else None
            return None if v is None or (isinstance(v, float) and not np.isfinite(v)) else v

        state = {"t": get(lrow, "t"), "step": get(lrow, "step")}
        # When the older of the two sides sent this step's telemetry (node wall clock):
        # clients measure the live feed's end-to-end latency against it.
        walls = [n.telemetry_wall for n in self._nodes.values() if n.telemetry_wall]
        state["telemetry_wall_time"] = min(walls) if walls else None
        # the joints are the record's: theta_<joint> per joint of the run's arm
        joints = [c[len("theta_"):] for c in cols if c.startswith("theta_")]
        for side, row in (("l", lrow), ("f", frow)):
            for ax in joints:
                state[f"theta_{side}_{ax}"] = get(row, f"theta_{ax}")
                state[f"tau_{side}_{ax}"] = get(row, f"tau_e_{ax}")
                state[f"i_{side}_{ax}"] = get(row, f"i_{ax}")
            state[f"compute_ms_{side}"] = get(row, "compute_ms")
        for ax in joints:
            tl, tf = state[f"theta_l_{ax}"], state[f"theta_f_{ax}"]
            state[f"error_{ax}"] = None if tl is None or tf is None else tl - tf

        for side, role in (("l", "leader"), ("f", "follower")):
            node = self._nodes[role]
            code = (lrow if side == "l" else frow)[ix["safety_state"]] \
                if "safety_state" in ix else None
            state[f"safety_{side}"] = SafetyState.from_code(int(code)).value \
                if code is not None else node.state
            state[f"link_{side}"] = node.link
            key = self._keys.get(role)
            state[f"epoch_{side}"] = key["epoch"] if key else None
            state[f"fingerprint_{side}"] = key["fingerprint"] if key else None
            state[f"deadline_misses_{side}"] = node.misses
        state["safety"] = SafetyState.worst((state["safety_l"], state["safety_f"])).value
        if self._failure is not None:
            state["status"], state["failure"] = "failed", self._failure
        return state

    # ---------------------------------------------------------------- the end
    def _wait_node(self, node: _Node, rc: int) -> None:
        """Notice a node's exit at once; one that dies fails the run within a period."""
        if rc == 0 or self._failure is not None or self._sink is None \
                or self._run_id is None:  # a start that failed cleans up by itself
            return
        how = describe_exit(rc)
        tail = node.sup.log_tail(300)
        reason = (f"the {node.role} node died ({how}) after step {node.top}"
                  + (f": {tail}" if tail and rc > 0 else ""))
        self._failure = reason
        self._failed_at = time.monotonic()
        log.error("run %s: %s", self._run_id, reason)
        sink = self._sink
        sink.event({"kind": "node_died", "step": node.top, "node": node.role,
                    "detail": {"node": node.role, "exit_code": rc, "reason": reason,
                               "detected_at": time.time()}})
        sink.failing(reason)  # the run says "failed" now, not when the survivor is collected
        lead, foll = self._nodes.get("leader"), self._nodes.get("follower")
        if lead is not None and foll is not None and lead.latest and foll.latest \
                and lead.columns is not None:
            sink.state(self._live_state(list(lead.columns), lead.latest, foll.latest))
        else:
            sink.state({"status": "failed", "failure": reason})
        survivors = [n for n in self._nodes.values() if n is not node and n.proc.poll() is None]
        # The survivor's watchdog puts it in safe hold (its arm holds still); give it
        # that moment, then stop it so it hands over its complete record.
        time.sleep(min(0.5, max(0.1, 15 * self._period)))
        for other in survivors:
            other.send({"cmd": "stop"})

    def _dead_side(self, node: _Node, survivor: Any) -> Any:
        """A NaN record on the survivor's steps, with the dead node's unmerged rows."""

        steps = np.asarray(survivor["step"], dtype=np.int64)
        data = {"step": steps, "t": np.asarray(survivor["t"], dtype=np.float64)}
        with node.lock:
            cols, rows = node.columns, dict(node.rows)
        if cols and rows:
            pos = {int(k): i for i, k in enumerate(steps.tolist())}
            arrays = {c: np.full(steps.shape[0], np.nan) for c in cols if c not in data}
            for k, row in rows.items():
                i = pos.get(int(k))
                if i is None:
                    continue
                for j, c in enumerate(cols):
                    if c in arrays:
                        arrays[c][i] = row[j]
            data.update({c: a for c, a in arrays.items()})
        return NodeRecord(node.role, data, {"role": node.role, "died": True})

    def _watch(self, run_id: int) -> None:
        nodes = dict(self._nodes)
        for node in nodes.values():
            node.proc.wait()
        for node in nodes.values():
            # The reader may still be behind on the node's last lines ("record", "bye").
            node.sup.reader.join(30.0)
        sink = self._sink
        status, reason, metrics = "completed", None, {}
        cols: list[str] | None = None
        data: np.ndarray | None = None
        try:
            records = {}

            for role, node in nodes.items():
                path = node.record_path
                if not path and node.proc.returncode == 0 and node.expected_record is not None \
                        and node.expected_record.exists():
                    # Exit 0 writes the record before exiting (atomic rename); its
                    # "record" message can be lost when the node's outgoing queue is full.
                    path = str(node.expected_record)
                if path and Path(path).exists():
                    records[role] = NodeRecord.from_npz(path)
            if records:
                full = dict(records)
                for role in ROLES:
                    if role not in full:  # died without a record: the survivor's steps
                        full[role] = self._dead_side(nodes[role], next(iter(records.values())))
                with self._store_lock:
                    rec = self._merge(full["leader"], full["follower"])
                    cols, data = _trial_array(rec)
                metrics = self._metrics(rec, records) if len(records) == 2 else \
                    self._counter_metrics(records)
            if self._failure is not None:
                status, reason = "failed", self._failure
            elif len(records) < 2:
                missing = [r for r in ROLES if r not in records]
                codes = {r: nodes[r].proc.returncode for r in ROLES}
                errors = {r: nodes[r].sup.log_tail(400) for r in missing}
                status = "failed"
                reason = f"no record from {missing} (exit codes {codes}): {errors}"
            elif self._stop_reason:
                status, reason = "stopped", self._stop_reason
        except Exception as exc:  # never leave a run open
            log.exception("run %d: collecting the node records failed", run_id)
            status, reason = "failed", f"collecting the node records failed: {exc}"
        try:
            if sink is not None:
                sink.finished(status=status, reason=reason, metrics=metrics,
                              columns=cols, data=data)
        finally:
            with self._lock:
                self._run_id = None
            self._idle.set()

    def _counter_metrics(self, records: dict[str, Any]) -> dict[str, Any]:
        """What the nodes' own counters say: misses, skipped periods, the missed share."""

        out: dict[str, Any] = {"counters": {}, "link": {}}
        misses = skipped = 0
        share = 0.0
        hold = SafetyState.SAFE_HOLD.code
        safety = {"safe_hold_steps": 0, "faults": 0}
        for role, r in records.items():
            meta = r.meta
            counters = dict(meta.get("counters") or {})
            out["counters"][role] = counters
            out["link"][role] = meta.get("link", {})
            m = int(counters.get("deadline_misses", int(np.sum(r["deadline_miss"]))))
            sk = int(counters.get("skipped_periods", 0))
            misses += m
            skipped += sk
            out.setdefault("deadline_misses_by_node", {})[role] = m
            out.setdefault("skipped_periods_by_node", {})[role] = sk
            periods = len(r) + sk  # the periods this node's clock ran through
            if periods:
                share = max(share, m / periods)
            safety["safe_hold_steps"] += int(np.sum(np.asarray(r["safety_state"]) == hold))
            safety["faults"] += int(counters.get("faults", 0))
        out.update(deadline_misses=misses, skipped_periods=skipped,
                   missed_share=round(share, 6), safety=safety)
        return out

    def _metrics(self, rec: Any, records: dict[str, Any]) -> dict[str, Any]:

        metrics = compute_metrics(rec, block_axis=self._block_axis)
        # The record's flags undercount: a skipped period has no row. The nodes count both.
        metrics.update(self._counter_metrics(records))
        return metrics

    # ---------------------------------------------------------------- commands
    def _broadcast(self, cmd: dict[str, Any], roles: tuple[str, ...] = ROLES) -> None:
        if self._run_id is None:
            raise RealtimeUnavailable("no real-time trial is active")
        for role in roles:
            node = self._nodes.get(role)
            if node is not None:
                node.send(cmd)

    def stop(self, reason: str) -> None:
        """Ask both nodes to stop (they zero the current and hand over their records)."""
        self._stop_reason = reason
        self._broadcast({"cmd": "stop"})

    def estop(self) -> None:
        """E-stop both nodes now (zero current within one period); no-op when idle."""
        if self._run_id is None:
            return
        self._broadcast({"cmd": "estop"})

    def resume(self) -> None:
        """Leave safe hold / e-stop on both nodes."""
        self._broadcast({"cmd": "resume"})

    def rotate_keys(self, node: str) -> list[dict[str, Any]]:
        """Ask one node or both to rotate; the new fingerprints arrive as key events."""
        roles = ROLES if node == "both" else (node,)
        if self._config.get("mode") == "plain":
            raise RealtimeUnavailable("this real-time trial runs in plain mode: no keys")
        self._broadcast({"cmd": "rotate"}, roles)
        return [{**self._keys.get(r, {"node": r}), "rotation": "requested"} for r in roles]

    def set_target(self, theta: Sequence[float]) -> None:
        """Interactive operator: move the leader's hand targets (rad, one per joint of
        the run's arm).

        Raises:
            ConfigError: not one finite angle per joint (nothing is sent).
        """
        if self._run_id is None:
            return
        names = resolve_arm(self._config.get("arm", "seed")).names
        self._broadcast({"cmd": "target", "theta": target_vector(theta, names)}, ("leader",))

    def key_status(self) -> list[dict[str, Any]]:
        """Per node: group, epoch, public-key fingerprint, creation time."""
        return [dict(v) for v in self._keys.values()]

    def active_run(self) -> int | None:
        """The active real-time run id, if any."""
        return self._run_id

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until no trial is active (its record stored); True if idle in time."""
        return self._idle.wait(timeout)

    def shutdown(self, timeout: float = 10.0, reason: str = "server shut down") -> None:
        """Stop an active trial, wait for the nodes and for its record to be stored.

        Nodes that do not stop within ``timeout`` are killed (their arms lose current
        with the process); the run is then finished as ``failed`` by the watcher.
        """
        if self._run_id is None:
            return
        with contextlib.suppress(RealtimeUnavailable):
            self.stop(reason)
        deadline = time.monotonic() + timeout
        for node in list(self._nodes.values()):
            try:
                node.sup.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("node %s did not stop in %.1f s; killing it", node.role, timeout)
                node.sup.kill()
        self._idle.wait(max(1.0, deadline - time.monotonic()) + 10.0)


def merge_node_recovery(recovery_dir: Path, configs: Any = None, *,
                        lone_after_s: float = 10.0, skip: Any = ()) -> list[Path]:
    """Merge ``run-<id>-leader.npz`` + ``run-<id>-follower.npz`` into ``run-<id>.npz``.

    Runs before the generic recovery importer, which then merges the rows the database
    does not have yet (by step). A lone side is merged against an empty peer (its own
    columns are kept; the peer's are NaN). ``configs(run_id) -> dict | None`` gives the
    run's config, for the contact columns of its scenario. A lone side younger than
    ``lone_after_s`` waits (its peer may still be writing; merging it alone would store
    its steps with the peer's columns NaN for good). Runs in ``skip`` are left alone.
    The node files move to ``imported/``.
    """
    import re


    recovery_dir = Path(recovery_dir)
    if not recovery_dir.is_dir():
        return []
    pairs: dict[str, dict[str, Path]] = {}
    for path in recovery_dir.iterdir():
        m = re.fullmatch(r"run-(\d+)-(leader|follower)\.npz", path.name)
        if m:
            pairs.setdefault(m.group(1), {})[m.group(2)] = path
    written = []
    done = recovery_dir / "imported"
    now = time.time()
    for run, sides in sorted(pairs.items()):
        if int(run) in skip:
            continue
        if len(sides) == 1:
            try:
                age = now - next(iter(sides.values())).stat().st_mtime
            except OSError:
                continue
            if age < lone_after_s:
                continue
        try:
            recs = {r: NodeRecord.from_npz(p) for r, p in sides.items()}
        except (OSError, ValueError, KeyError) as exc:
            log.error("recovery: cannot read node records of run %s: %s", run, exc)
            continue
        for role in ROLES:
            if role not in recs:
                other = next(iter(recs.values()))
                recs[role] = NodeRecord(role, {"step": other["step"], "t": other["t"]})
        cfg = None
        if configs is not None:
            try:
                cfg = configs(int(run))
            except Exception:
                log.exception("recovery: no config for run %s", run)
        block, axis, bmeta = scene_block(cfg) if cfg else (None, "yaw", None)
        trial = TrialRecord.from_nodes(recs["leader"], recs["follower"],
                                       meta={"recovered_from": sorted(sides), "block": bmeta},
                                       block=block, block_axis=axis)
        out = recovery_dir / f"run-{run}.npz"
        trial.to_npz(out)
        written.append(out)
        done.mkdir(exist_ok=True)
        for p in sides.values():
            os.replace(p, done / p.name)
    return written
