"""One side (leader or follower) in real time: the node's step loop.

Every period T the node

1. waits for the deadline (sleeps to just before it, spins the rest) and records the
   start jitter;
2. reads the arm, computes ω by pseudo-differentiation and f̂(θ, ω);
3. runs the controller of each joint on the latest valid peer input (encrypted: the
   peer's ciphertexts were pre-decrypted when their packet arrived), applies the
   current after the plant-side limits (saturation, joint range);
4. sends θ_k and τ̂_e,k to the peer (under the peer's key) in one authenticated packet;

and between periods it receives and checks packets, pre-decrypts peer inputs,
refills randomizer pools, runs the key-rotation protocol, the watchdog and the
supervisor channel. The step itself does no work that could have been done earlier.

Steps 2–4 are the :class:`~encbilat.node.side.Side` the lock-step runner also steps
(sense, controllers, limits, actuate, outgoing; one :class:`~encbilat.steprow.StepRow`
per period); this module keeps the clock, the handshake, the watchdog and safety
states, the commands, the key rotation (:class:`~encbilat.node.rotation.KeyRotation`),
deadline misses (:class:`DeadlineMisses`) and the telemetry.

Safety (see :mod:`encbilat.node.safety`): peer silent for more than
``watchdog_periods`` → SAFE_HOLD (the follower holds its last angle with a local
plaintext position loop, the leader drops force feedback); a decoded value beyond
its bound → fault → SAFE_HOLD; e-stop → zero current from the next period; nothing
resumes without a resume command.

Key rotation (``rotate`` command or ``rotate_every_s``): the node builds a new key's
tables and Enc(Φ) in slices in the slack of its periods, announces it (epoch e+1)
with a switch step; the peer acknowledges, builds its table of the new key in its
slack and then encrypts under it; the node switches its controllers at the switch
step, keeps the old secret for ``grace_steps`` (longer, up to 3 s, until the peer's
data comes under the new key) and then drops it; data under a retired epoch is then
rejected by the link ("epoch").
"""

from __future__ import annotations

import gc
import math
import os
import select
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from encbilat.control.factory import SideKeys, build_side_controllers
from encbilat.control.interface import (
    JointController,
    PeerMessage,
    PooledController,
    ResumableController,
)
from encbilat.control.plain import PlainJointController
from encbilat.crypto import KeyPair
from encbilat.errors import (
    ConfigError,
    DecodeBoundError,
    EncbilatError,
    KeyEpochError,
    SafetyFault,
)
from encbilat.link import LinkConfig, LinkReceiver, LinkSender, PacketType
from encbilat.link.transport import SocketTransport
from encbilat.node.channel import parse_target
from encbilat.node.config import NodeConfig
from encbilat.node.resync import ResyncRamp
from encbilat.node.rotation import KeyRotation, RotationState
from encbilat.node.safety import SafetyMonitor, SafetyState
from encbilat.node.side import Side
from encbilat.plant.driver import BrakedArm, OperatorTargetArm, SimulationFlag
from encbilat.record import NodeRecordBuilder, node_columns
from encbilat.steprow import JOINTS

__all__ = ["JOINTS", "DeadlineMisses", "NodeResult", "RealtimeNode"]

_SPIN_S = 0.0004  # at most: sleep until this long before the deadline, then spin
_SPIN_MIN_S = 0.00005  # never spin less than this (timer slack, the final perf_counter)
_MAX_MISS_EVENTS = 50  # pool misses beyond this are counted, not logged one by one
_SLACK_STARVED = 50  # periods without a slack slice before one is forced


@dataclass
class NodeResult:
    """What a node hands its supervisor at the end of a trial."""

    role: str
    record: Any  # encbilat.record.NodeRecord
    events: list[dict]
    link: dict[str, int]
    counters: dict[str, int]
    keys: list[dict]
    record_path: str | None = None
    extra: dict = field(default_factory=dict)


class RealtimeNode:
    """A leader or follower node running in real time.

    Parameters
    ----------
    config : NodeConfig
        Validated configuration.
    link_secret : bytes
        The session's 32-byte link secret.
    transport : DatagramTransport
        Where packets go (UDP in production; any transport in tests).
    arm : ArmDriver
        The arm (in-process simulation, remote bridge or hardware).
    setup : encbilat.node.plant.SideSetup
        Controller matrices, signal bounds, f̂ models and limits of this side.
    channel : SupervisorChannel or None
        Telemetry out, commands in.
    """

    def __init__(self, config: NodeConfig, *, link_secret: bytes, transport: Any, arm: Any,
                 setup: Any, channel: Any = None, group: Any = None) -> None:
        self.cfg = config
        self.role = config.role
        self.arm = arm
        self.setup = setup
        self.transport = transport
        self.channel = channel
        self.group = group
        self.monitor = SafetyMonitor(node=self.role)
        n_joints = len(setup.joints)
        link_cfg = LinkConfig(session_id=config.session_id, mode=config.mode,
                              group=group if config.mode == "encrypted" else None,
                              max_age_steps=config.stale_steps, joints=n_joints)
        self.tx = LinkSender(link_secret, link_cfg, self.role)
        self.rx = LinkReceiver(link_secret, link_cfg, self.role)
        self.counters: Counter[str] = Counter()
        #: the arm's joint names (record and packet order)
        self.joints: tuple[str, ...] = tuple(setup.joints)
        lim = setup.limits
        # The period's phases (sense, controllers, limits, actuate, outgoing): the same
        # Side the lock-step runner steps; the controllers come with the handshake.
        self.side = Side(
            self.role, arm, {}, setup.f_models, config.period_s,
            dict(zip(self.joints, setup.g_p)), joints=self.joints,
            current_max=dict(zip(self.joints, lim.current_max.tolist())),
            angle_min=dict(zip(self.joints, lim.angle_min.tolist())),
            angle_max=dict(zip(self.joints, lim.angle_max.tolist())))
        self.record = NodeRecordBuilder(self.role, node_columns(self.joints))
        self.keys_log: list[dict] = []
        self._commands: list[dict] = []
        self._cmd_lock = threading.Lock()
        self._keypair: Any = None
        self._peer_pk: Any = None
        self._ctrl: dict[str, JointController] = {}
        # the controllers with randomizer pools (set with _ctrl, in _build_controllers)
        self._pooled: list[PooledController] = []
        self._k = 0
        self._last_peer_data_step = -1
        self._last_peer_rx_k = -1
        self._silent_steps = 0  # executed periods since the last authenticated packet
        self._spin_s = _SPIN_S
        self._spin_cap = _SPIN_S
        self._wake_late = _SPIN_S / 1.5
        self._brake_released = False
        self._peer_used_step = -1
        self._peer_fresh = False
        self._hold_angles: np.ndarray | None = None
        self._hold_ctrl: dict[str, PlainJointController] | None = None
        self._observers: dict[str, tuple[float, float, float]] = {}
        self._start_wall: float | None = None
        #: the own-key rotation's state (the crypto calls stay in this class)
        self.rotation = KeyRotation(config.period_s, config.grace_steps)
        self._next_rotation_k: int | None = None
        self._peer_stopped = False
        self._prev_pending: dict[str, PeerMessage] | None = None
        self._bumpless = False
        # Work done in the slack of the periods, a slice at a time (key rotation: the new
        # key's tables and Enc(Φ); a peer's rotated key): (name, generator, on_done).
        self._slack: list[tuple[str, Any, Any]] = []
        self._slice_ns = 1_000_000  # longest recent slice's CPU time (decaying max)
        self._slack_idle = 0  # periods with slack work pending but no slice run
        #: CPU time (ns, this thread) per phase of the stepping loop; see :meth:`run`
        self.phase_ns: Counter[str] = Counter()
        self._pool_misses_seen = 0
        self._pool_miss_events = 0
        self._resync: ResyncRamp | None = None  # the follower's ramp back to the leader

    # ------------------------------------------------------------------ commands

    def link_stats(self) -> dict[str, int]:
        """Receiver counts (accepted, one per rejection reason) plus ``foreign``:
        datagrams from a source address other than the peer's, dropped by the UDP
        transport before the MAC check."""
        t = self.transport
        return {**self.rx.stats(), "foreign": t.foreign if isinstance(t, SocketTransport) else 0}
    def command(self, cmd: dict) -> None:
        """Queue a supervisor command (thread-safe); e-stop takes effect next period."""
        if cmd.get("cmd") == "estop":
            # Act before the queue is drained: the next step already writes zero current.
            self.monitor.estop(self._k, "e-stop command")
        with self._cmd_lock:
            self._commands.append(cmd)

    def _take_commands(self) -> list[dict]:
        with self._cmd_lock:
            cmds, self._commands = self._commands, []
        return cmds

    # ------------------------------------------------------------------ keys
    def _new_keypair(self, epoch: int) -> Any:
        kp = KeyPair.generate(self.group, epoch=epoch)
        self.keys_log.append({"node": self.role, "epoch": epoch, "fingerprint": kp.fingerprint,
                              "group": self.group.name, "created": time.time(),
                              "retired": None})
        self._send_channel({"type": "keys", "epoch": epoch, "fingerprint": kp.fingerprint,
                            "group": self.group.name})
        return kp

    def _send_channel(self, msg: dict, *, droppable: bool = False) -> None:
        if self.channel is not None:
            self.channel.send(msg, droppable=droppable)

    def _event(self, kind: str, detail: str = "") -> None:
        ev = self.monitor.log(self._k, kind, detail)
        self._send_channel({"type": "event", **ev.to_dict()})

    # ------------------------------------------------------------------ handshake
    def handshake(self, timeout_s: float = 30.0, *, start_delay_s: float = 0.15) -> None:
        """Exchange public keys, get both sides ready, agree on the start; raises on timeout.

        1. Both send hellos (public keys). On the peer's hello a side builds its
           controllers (Enc(Φ), fixed-base tables: up to ~1 s at ffdhe3072) and only
           then acknowledges: an ack means "ready".
        2. The leader, ready and acknowledged, picks the wall-clock start of step 0 and
           sends it in its acks (the header's step field, µs since the epoch); the
           follower confirms (an ack with step 1). Both start their periods then, so
           their steps line up in time (on two hosts as well as their clocks agree:
           run NTP/PTP).
        """

        if self.cfg.mode == "encrypted":
            self._keypair = self._new_keypair(0)
        deadline = time.monotonic() + timeout_s
        ready = peer_ready = confirmed = False
        next_send = 0.0
        while time.monotonic() < deadline:
            now = time.monotonic()
            if self.role == "leader" and ready and peer_ready and self._start_wall is None:
                self._start_wall = time.time() + start_delay_s
            if now >= next_send:
                pk = self._keypair.public if self._keypair is not None else None
                self.transport.send(self.tx.pack_hello(0, public_key=pk))
                if ready:
                    self.transport.send(self.tx.pack_key_ack(self._ack_step(), epoch=0))
                next_send = now + 0.03
            if self._start_wall is not None and (
                    confirmed or (self.role == "leader" and time.time() > self._start_wall)):
                break
            data = self.transport.recv()
            if data is None:
                time.sleep(0.002)
                continue
            pkt = self.rx.accept(data)
            if pkt is None:
                continue
            if pkt.type == PacketType.HELLO and not ready:
                if self.cfg.mode == "encrypted":
                    self._peer_pk = pkt.payload.public_key
                self._build_controllers()
                ready = True
                next_send = 0.0  # acknowledge at once
            elif pkt.type == PacketType.KEY_ACK:
                peer_ready = True
                if self.role == "follower" and pkt.step > 10**15:
                    self._start_wall = pkt.step / 1e6
                    confirmed = True
                elif self.role == "leader" and pkt.step == 1:
                    confirmed = True
            elif pkt.type == PacketType.DATA and ready:
                peer_ready = confirmed = True  # the peer already runs
                if self._start_wall is None:
                    self._start_wall = time.time()
        else:
            raise SafetyFault(f"{self.role}: no handshake with the peer within {timeout_s} s")
        # The follower confirms the start (a few times: UDP may drop one).
        for _ in range(3):
            self.transport.send(self.tx.pack_key_ack(self._ack_step(), epoch=0))
        self._event("handshake", "public keys exchanged" if self._peer_pk else "plain mode")

    def _ack_step(self) -> int:
        """What this side's key-ack carries in its step field (see :meth:`handshake`)."""
        if self.role == "leader":
            return int(self._start_wall * 1e6) if self._start_wall is not None else 0
        return 1 if self._start_wall is not None else 0

    def _build_controllers(self) -> None:
        keys = None
        if self.cfg.mode == "encrypted":
            keys = SideKeys(own=self._keypair, peer_public=self._peer_pk)
        self._ctrl = build_side_controllers(
            self.cfg.mode, self.role, self.setup.phis, keys=keys, gamma_c=self.cfg.gamma_c,
            gamma_p=self.cfg.gamma_p, xi_bounds=self.setup.xi_bounds, shadow=True,
            joints=self.joints)
        self._pooled = [c for c in self._ctrl.values() if isinstance(c, PooledController)]
        self.side.set_controllers(self._ctrl)

    # ------------------------------------------------------------------ rotation
    def _start_rotation(self) -> None:
        if self.cfg.mode != "encrypted" or self.rotation.state is not RotationState.IDLE:
            return
        epoch = self._keypair.epoch + 1
        kp = self._new_keypair(epoch)
        ctrls = list(self._ctrl.values())

        def build() -> Any:
            # The new key's table (≈ 86k mulmods at ffdhe2048) and Enc(Φ) are built a
            # slice at a time in the slack of the periods, on this thread: no helper
            # thread competes for the GIL while a period runs.
            for ctrl in ctrls:
                yield from ctrl.prepare_rotation_steps(kp)  # type: ignore[attr-defined]

        self.rotation.start(kp)
        self._add_slack("key_rotation", build(), self.rotation.built)
        self._event("key_rotation_started", f"epoch {epoch}")

    def _release(self, tables: list[Any]) -> None:
        """Free tables of retired keys in slack slices (freeing 26 MB at once: ~10 ms)."""
        unique = list({id(t): t for t in tables if t is not None}.values())
        if not unique:
            return

        def free() -> Any:
            while unique:
                table = unique.pop()
                # still cached (a key still in use somewhere in this process)? keep it
                if sys.getrefcount(table) > 2:
                    continue
                yield from table.release_steps()

        self._add_slack("release", free(), lambda exc: None)

    def _add_slack(self, name: str, gen: Any, on_done: Any) -> None:
        self._slack.append((name, gen, on_done))

    def _run_slack(self, until: float) -> int:
        """Advance the slack work by slices while ``until`` (perf_counter) is not near.

        Returns the number of slices run (0: none fits before ``until``).
        """
        ran = 0
        # (capped at half a period, so one freak slice cannot block the work for good)
        need_s = 1.5e-9 * min(self._slice_ns, 0.5e9 * self.cfg.period_s)
        while self._slack:
            # a slice must end before the deadline: 1.5 times the longest recent one;
            # after _SLACK_STARVED periods without one (an overloaded host), one runs
            # anyway: a late period is better than a rotation that never completes
            if time.perf_counter() + need_s > until and \
                    self._slack_idle < _SLACK_STARVED:
                break
            if self._slack_idle >= _SLACK_STARVED:
                self.counters["slack_forced"] += 1
            self._slack_idle = 0
            ran += 1
            _name, gen, on_done = self._slack[0]
            t0 = time.thread_time_ns()
            exc: BaseException | None = None
            finished = False
            try:
                next(gen)
            except StopIteration:
                finished = True
            except Exception as err:  # reported through on_done, on this thread
                exc, finished = err, True
            dt = time.thread_time_ns() - t0
            self.phase_ns["rotation"] += dt
            # a slowly decaying maximum: slices differ (a table chunk, a step set, a
            # Diffie–Hellman value), and the longest one must still fit
            self._slice_ns = max(50_000, dt, int(0.97 * self._slice_ns))
            if finished:
                self._slack.pop(0)
                on_done(exc)
        if not ran:
            self._slice_ns = int(0.97 * self._slice_ns)
        return ran

    def _rotation_tick(self) -> None:
        rot = self.rotation
        k = self._k
        if rot.ready:
            if rot.error is not None:
                self._event("key_rotation_failed", str(rot.error))
                rot.fail()
                return
            kp = rot.keypair
            switch_step = rot.announce(k)
            self.rx.set_valid_epochs({self._keypair.epoch, kp.epoch})
            self.transport.send(self.tx.pack_key_announce(
                k, public_key=kp.public, epoch=kp.epoch, switch_step=switch_step))
            self._event("key_announced", f"epoch {kp.epoch}, switch at step {switch_step}")
        elif rot.state is RotationState.ANNOUNCED:
            if rot.reannounce_due(k):
                # Re-announce until acked, as a fresh packet (same bytes would be a replay).
                kp = rot.keypair
                assert rot.switch_step is not None  # ANNOUNCED always carries its step
                self.transport.send(self.tx.pack_key_announce(
                    k, public_key=kp.public, epoch=kp.epoch, switch_step=rot.switch_step))
            if rot.switch_due(k):
                for ctrl in self._ctrl.values():
                    ctrl.switch_own_key()  # type: ignore[attr-defined]
                old = self._keypair
                self._keypair = rot.switched(k, old.epoch)
                self._event("key_switched", f"epoch {old.epoch} -> {self._keypair.epoch}")
        if rot.retire_due(k, self._epoch()):  # (plain mode: no key, never retiring)
            retired: list[Any] = []
            for ctrl in self._ctrl.values():
                retired += ctrl.retire_old_key() or []  # type: ignore[attr-defined]
            self._release(retired)
            self.rx.set_valid_epochs({self._keypair.epoch})
            epoch = rot.retired()
            for entry in self.keys_log:
                if entry["epoch"] == epoch and entry["retired"] is None:
                    entry["retired"] = time.time()
            self._event("key_retired", f"epoch {epoch} dropped")
        if (self.cfg.rotate_every_s and self._next_rotation_k is not None
                and k >= self._next_rotation_k):
            self._next_rotation_k = k + max(1, round(self.cfg.rotate_every_s / self.cfg.period_s))
            self._start_rotation()

    def _prepare_peer_key(self, pk: Any) -> None:
        """Start encrypting under the peer's rotated key once its table is built.

        Its values are decrypted with it at once (the peer may switch first); what we
        send stays under the previous peer key (accepted by the peer for its grace
        window) until the table is ready, built in slack slices.
        """
        ctrls = list(self._ctrl.values())
        for ctrl in ctrls:
            ctrl.note_peer_key(pk)  # type: ignore[attr-defined]

        def build() -> Any:
            for ctrl in ctrls:
                yield from ctrl.prepare_peer_key_steps(pk)  # type: ignore[attr-defined]

        def done(exc: BaseException | None) -> None:
            if exc is not None:
                self._event("peer_key_failed", str(exc))
                return
            if pk is not self._peer_pk:
                return  # superseded by a newer announce meanwhile
            previous: list[Any] = []
            for ctrl in self._ctrl.values():
                previous += ctrl.set_peer_key(pk) or []  # type: ignore[attr-defined]
            self._release(previous)
            self._event("peer_key_in_use", f"peer epoch {pk.epoch}")

        # ahead of our own (much longer) key build: the peer drops its old key after its
        # grace window, and until this is done we still encrypt under that key
        self._slack.insert(0, ("peer_key", build(), done))

    # ------------------------------------------------------------------ receive
    def _receive(self) -> None:
        newest: Any = None
        while True:
            data = self.transport.recv()
            if data is None:
                break
            t_acc = time.thread_time_ns()
            pkt = self.rx.accept(data)
            self.phase_ns["validation"] += time.thread_time_ns() - t_acc
            if pkt is None:
                continue
            self._last_peer_rx_k = self._k
            self._silent_steps = 0
            t = pkt.type
            if t == PacketType.DATA:
                self.rotation.note_peer_epoch(int(pkt.epoch))
                if pkt.step > self._last_peer_data_step and (
                        newest is None or pkt.step > newest.step):
                    newest = pkt
                else:
                    self.counters["out_of_order_data"] += 1
            elif t == PacketType.KEY_ANNOUNCE:
                pay = pkt.payload
                if self._peer_pk is None or pay.epoch > self._peer_pk.epoch:
                    self._peer_pk = pay.public_key
                    self._prepare_peer_key(pay.public_key)
                    self._event("peer_key", f"peer epoch {pay.epoch}")
                self.transport.send(self.tx.pack_key_ack(self._k, epoch=pay.epoch))
            elif t == PacketType.KEY_ACK:
                self.rotation.ack(int(pkt.epoch))
            elif t == PacketType.STOP:
                self._peer_stopped = True
                self._event("peer_stop", f"reason {pkt.payload.reason}")
            elif t == PacketType.HELLO:
                # The peer restarted its handshake loop late: answer with an ack.
                self.transport.send(self.tx.pack_key_ack(self._k, epoch=0))
        if newest is not None:
            values = newest.payload.values
            enc = self.cfg.mode == "encrypted"
            # (the link parsed the ciphertexts with Ciphertext.from_bytes: validated)
            msgs = {joint: PeerMessage(values[2 * n], values[2 * n + 1], newest.epoch,
                                       newest.step, enc)
                    for n, joint in enumerate(self.joints)}
            t_in = time.thread_time_ns()
            try:
                self.side.incoming(msgs)
                self._last_peer_data_step = newest.step
                self._peer_fresh = True
            except KeyEpochError as exc:
                self.counters["epoch_after_accept"] += 1
                self._event("peer_input_rejected", str(exc))
            except EncbilatError as exc:
                self.counters["peer_input_fault"] += 1
                self._fault(f"peer input rejected by the plant side: {exc}")
            finally:
                self.phase_ns["unmask"] += time.thread_time_ns() - t_in

    # ------------------------------------------------------------------ safety
    def _fault(self, reason: str) -> None:
        self.counters["faults"] += 1
        ev = self.monitor.enter_safe_hold(self._k, reason)
        self._event("fault", reason)
        if ev is not None:
            self._send_channel({"type": "event", **ev.to_dict()})

    def _apply_commands(self) -> bool:
        stop = False
        for cmd in self._take_commands():
            name = cmd.get("cmd")
            if name == "estop":
                self.monitor.estop(self._k, "e-stop command")
                self._send_channel({"type": "event", "step": self._k, "kind": "estop",
                                    "detail": "e-stop command", "node": self.role})
            elif name == "resume":
                if self.monitor.resume(self._k) is not None:
                    self._send_channel({"type": "event", "step": self._k, "kind": "resume",
                                        "detail": "resume command", "node": self.role})
                    self._hold_angles = None
                    self._hold_ctrl = None
                    self._last_peer_rx_k = self._k  # give the peer a fresh watchdog window
                    self._silent_steps = 0
                    self._build_controllers_keep_keys()
                    # The rebuilt controllers have no peer input yet: hold still until the
                    # peer's next data packet instead of stepping Φ on θ_peer = 0.
                    self._last_peer_data_step = -1
                    self._bumpless = True
                    if self.role == "follower":
                        self._resync = ResyncRamp(self.cfg.period_s)
            elif name == "rotate":
                self._start_rotation()
            elif name == "stop":
                stop = True
            elif name == "target":
                self._apply_target(cmd)
            else:
                self.counters["bad_commands"] += 1
        return stop

    def _apply_target(self, cmd: dict) -> None:
        # Validated against this node's joints; a bad one is refused whole (no joint
        # moves), counted and reported so the supervisor's log says why.
        try:
            theta = parse_target(cmd, self.joints)
        except ConfigError as exc:
            self.counters["bad_commands"] += 1
            self._event("bad_command", str(exc))
            return
        if isinstance(self.arm, OperatorTargetArm):
            self.arm.set_operator_target(theta)

    def _build_controllers_keep_keys(self) -> None:
        # After a hold the controller states are stale; restart them from zero under
        # the current keys (a new Enc(Φ) is prepared, the keys do not change).
        self._build_controllers()

    def _sensed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The side's θ_k, ω_k, f̂_k as arrays (the hold's vector arithmetic)."""
        side = self.side
        return np.array(side.theta), np.array(side.omega), np.array(side.f_hat)

    def _hold_currents(self, theta: np.ndarray, omega: np.ndarray, f_hat: np.ndarray
                       ) -> np.ndarray:
        comp = f_hat / self.setup.torque_constant  # gravity + spring + friction compensation
        if self.role == "leader" or not self._ctrl:
            return comp  # force feedback dropped: the operator feels only the bare arm
        if self._hold_ctrl is None:
            # The follower holds its angle with a plaintext copy of the controller on the
            # plant side (Φ of :func:`~encbilat.node.plant.hold_params`: same observers,
            # stiffer position loop): its DOB absorbs the arm's true inertia, gravity and
            # the block, which a bare PD on the nominal model cannot. The observers go on
            # from the encrypted controller's decrypted state; the error starts at 0.
            self._hold_angles = theta.copy()
            self._hold_ctrl = {}
            for j, joint in enumerate(self.joints):
                _, _, q, z, i = _resumable(self._ctrl[joint]).state
                # Same estimates τ̂_d = q − J g_d ω, τ̂_e = z − J g_r ω under the hold's J.
                dj = float(self.setup.hold_inertia[j] - self.setup.nominal_inertia[j])
                prm = self.setup.params[joint]
                x0 = [0.0, 0.0, q + dj * prm.g_d * omega[j], z + dj * prm.g_r * omega[j], i]
                self._hold_ctrl[joint] = PlainJointController(
                    self.setup.hold_phis[joint], "follower", x0=x0)
        held = self._hold_angles
        if held is None:  # a resync ended: hold where the arm is now
            held = self._hold_angles = theta.copy()
        out = np.zeros(len(self.joints))
        for j, joint in enumerate(self.joints):
            hc = self._hold_ctrl[joint]
            # Peer = the held angle, and a peer reaction of −τ̂_e,own: the force channel
            # sums to zero, so the loop only holds position (stiff, with the DOB).
            hc.incoming(PeerMessage(float(held[j]), -hc.tau_e_own))
            out[j] = hc.step(float(theta[j]), float(omega[j]), float(f_hat[j])).current
            _, _, q, z, i = hc.state
            dj = float(self.setup.hold_inertia[j] - self.setup.nominal_inertia[j])
            prm = self.setup.params[joint]
            # Back to the bilateral controller's J̄ for a bumpless resume.
            self._observers[joint] = (q - dj * prm.g_d * omega[j], z - dj * prm.g_r * omega[j], i)
        return out

    def _resync_step(self, theta: np.ndarray, omega: np.ndarray, f_hat: np.ndarray
                     ) -> np.ndarray:
        # After a resume the follower's position loop follows a speed-limited ramp to the
        # leader (encbilat.node.resync); it sends heartbeats only, so the leader holds
        # until the ramp is done and both restart bumplessly.
        ramp = self._resync
        assert ramp is not None
        cmd = self._hold_currents(theta, omega, f_hat)
        peer = [_resumable(self._ctrl[j]).peer_theta for j in self.joints]
        if any(p is None for p in peer):
            return cmd  # no leader angle yet: hold where the arm is
        self._hold_angles = ramp.step([float(p) for p in peer if p is not None],
                                      [float(t) for t in theta])
        if ramp.done:
            self._resync = None
            self._hold_ctrl = None
            self._hold_angles = None
            self._event("resynced", f"follower at the leader after {ramp.steps} ramp steps "
                        f"(record step {self._k - self.setup.preroll_steps})")
        return cmd

    # ------------------------------------------------------------------ loop
    def run(self) -> NodeResult:
        """Enable the arm, run until the duration, a stop command or the peer's stop."""
        cfg = self.cfg
        T = cfg.period_s
        # Servo-on settling as in the lock-step runner: the arm on its holding brake
        # (where it has one) while the observers converge; those steps are not recorded.
        pre = self.setup.preroll_steps
        brake = self.arm.set_brake if isinstance(self.arm, BrakedArm) else None
        n_steps = None if cfg.duration_s is None else pre + round(cfg.duration_s / T)
        if cfg.rotate_every_s:
            self._next_rotation_k = max(1, round(cfg.rotate_every_s / T))
        if cfg.realtime_priority is not None:
            # Every thread of the process (channel reader/writer too): a thread at
            # normal priority preempted while holding the GIL would stall the loop.
            err = None
            for th in threading.enumerate():
                if th.native_id is not None:
                    err = err or _set_scheduler(cfg.realtime_priority, th.native_id)
            self._event("realtime_priority",
                        f"SCHED_FIFO {cfg.realtime_priority}" if err is None
                        else f"unavailable ({err}); running at normal priority")
        # The cyclic garbage collector can pause for milliseconds at any allocation:
        # keep it out of the periods (the loop makes no reference cycles; it collects
        # in idle time below and when the trial ends).
        # Spin at most a tenth of the period: a real-time-priority thread spinning long
        # (two nodes on two cores at T = 1 ms) starves the kernel's packet processing.
        self._spin_cap = min(_SPIN_S, 0.1 * T)
        self._spin_s = self._spin_cap  # shrinks to what the wake-ups need (_note_wake)
        self._wake_late = self._spin_s / 1.5
        gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        self.arm.enable()
        if brake is not None:
            brake(True)
        simulated = self.arm.simulated if isinstance(self.arm, SimulationFlag) else True
        start_wall = self._start_wall if self._start_wall is not None else time.time() + 0.01
        if self.role == "follower":
            # Half a period out of phase with the leader: each side's packet then
            # arrives mid-period at the other, T/2 before it is needed, instead of
            # racing the other's period boundary.
            start_wall += T / 2
        t0 = time.perf_counter() + (start_wall - time.time())
        t0_wall = start_wall
        late = time.perf_counter() - t0
        if late > 0:
            # Started after the agreed time (slow handshake): skip the missed pre-roll
            # steps so this node's step k still begins at t0 + k·T, like the peer's.
            self._k = min(pre, math.ceil(late / T))
        last_tele = 0
        batch: list[Sequence[float]] = []
        columns = list(self.record.columns)
        side = self.side
        n_joints = len(self.joints)
        deadlines = DeadlineMisses(self.counters)
        supervisor_lost_at: int | None = None
        gap_periods = 1  # periods since the previous executed step (1 without a skip)
        stop_reason = "duration reached"
        self.phase_ns.clear()
        executed = 0
        cpu0, wall0 = time.process_time(), time.perf_counter()
        try:
            while n_steps is None or self._k < n_steps:
                k = self._k
                late = time.perf_counter() - (t0 + k * T)
                if late > T:
                    # Stalled for more than a period (a VM or an overloaded host): drop the
                    # missed periods rather than run them back to back. Hardware moved on
                    # meanwhile (the derivative then spans the gap); a simulated arm is
                    # paused with the process that simulates it, so nothing happened there.
                    skipped = int(late // T)
                    if not simulated:
                        gap_periods = skipped + 1
                    deadlines.skipped(skipped)
                    self._k += skipped
                    k = self._k
                    if n_steps is not None and k >= n_steps:
                        break
                if k >= pre and not self._brake_released and brake is not None:
                    brake(False)
                    self._brake_released = True
                deadline = t0 + k * T
                self._wait_until(deadline)
                executed += 1
                t_start = time.perf_counter()
                c_start = time.thread_time_ns()
                jitter = t_start - deadline
                theta = side.sense(gap_periods)  # lists: arrays only for a hold (_sensed)
                gap_periods = 1
                state = self.monitor.state
                cmd: list[float] = [0.0] * n_joints
                outs = None
                stale = not self._peer_fresh
                if stale:
                    self.counters["stale_inputs"] += 1
                self._peer_fresh = False
                if state == SafetyState.RUNNING and self._last_peer_data_step < 0:
                    # No peer input yet: stepping Φ on a made-up θ_peer = 0 would kick the
                    # error states. Hold still (on the brake in the pre-roll) until it comes.
                    if k >= pre:
                        cmd = self._hold_currents(*self._sensed()).tolist()
                elif state == SafetyState.RUNNING and self._resync is not None:
                    cmd = self._resync_step(*self._sensed()).tolist()
                elif state == SafetyState.RUNNING:
                    if self._bumpless:
                        # First step after a resume: e = θ_peer − θ_own, ė = 0, and the
                        # observers where the hold left them (a jump would be a fault).
                        self._bumpless = False
                        for j, joint in enumerate(self.joints):
                            _resumable(self._ctrl[joint]).restart(
                                theta[j], self._observers.get(joint, (0.0, 0.0, 0.0)))
                    try:
                        outs = side.control()
                        cmd = [o.current for o in outs]
                    except DecodeBoundError as exc:
                        outs = None
                        self._fault(f"decoded value beyond its bound: {exc}")
                        state = self.monitor.state
                if state == SafetyState.SAFE_HOLD:
                    cmd = self._hold_currents(*self._sensed()).tolist()
                elif state in (SafetyState.ESTOP, SafetyState.STOPPED):
                    cmd = [0.0] * n_joints
                lim = side.limit(cmd)
                if lim.nonfinite:
                    self.counters["nonfinite_currents"] += 1
                if lim.joint_limit:
                    self.counters["joint_limit_events"] += 1
                side.apply(lim.applied)
                t_written = time.perf_counter()
                c_written = time.thread_time_ns()
                self.phase_ns["online"] += c_written - c_start
                compute = t_written - t_start
                miss = deadlines.step((t_written - deadline) > T)
                if state == SafetyState.RUNNING and self._ctrl and self._resync is None:
                    msgs = side.outgoing(k)
                    values: list[Any] = []
                    for joint in self.joints:
                        values += [msgs[joint].theta, msgs[joint].tau_e]
                    # the epoch of the peer key the values are under (the controllers
                    # move to a rotated peer key once its table is ready)
                    epoch = int(msgs[self.joints[-1]].epoch)
                    self.transport.send(self.tx.pack_data(k, values, epoch=epoch))
                elif k % 5 == 0:
                    self.transport.send(self.tx.pack_heartbeat(
                        k, state=state.wire, epoch=self._epoch()))
                self.phase_ns["send"] += time.thread_time_ns() - c_written
                if simulated:
                    self.arm.advance(T)
                if lim.saturated:
                    self.counters["saturation_steps"] += 1
                if k >= pre:
                    values_row = side.row_values(
                        k - pre, cmd, lim, outs, compute_ms=compute * 1e3,
                        jitter_ms=jitter * 1e3, deadline_miss=int(miss),
                        stale_input=int(stale), safety_state=state.code,
                        key_epoch=self._epoch())
                    self.record.append_row(values_row)
                    batch.append(values_row)
                # ---- between periods: everything that does not need the newest reading
                self._silent_steps += 1
                self._receive()
                # The watchdog counts periods this node actually ran: its own stall is
                # no evidence that the peer went silent.
                limit = cfg.watchdog_periods if self._last_peer_rx_k >= 0 else \
                    cfg.watchdog_periods + pre  # the peer may still be in its pre-roll
                if state == SafetyState.RUNNING and self._silent_steps > limit:
                    self._fault(f"peer silent for more than {cfg.watchdog_periods} periods"
                                if self._last_peer_rx_k >= 0 else
                                "no data from the peer since the start")
                self._rotation_tick()
                if self._apply_commands():
                    stop_reason = "stop command"
                    break
                if self._peer_stopped:
                    stop_reason = "peer stopped"
                    break
                self._refill(k + 1)
                if (k - last_tele) * T >= cfg.telemetry_period_s:
                    self._send_channel({"type": "samples", "columns": columns, "rows": batch,
                                        "wall_time": time.time()},
                                       droppable=True)
                    self._send_channel({"type": "heartbeat", "step": k,
                                        "state": self.monitor.state.value,
                                        "link": self.link_stats(),
                                        "counters": dict(self.counters)}, droppable=True)
                    batch = []
                    last_tele = k
                if self.channel is not None and self.channel.lost.is_set():
                    if supervisor_lost_at is None:
                        supervisor_lost_at = k
                        self._fault("supervisor lost (pipe closed)")
                    elif (k - supervisor_lost_at) * T > 0.5:
                        stop_reason = "supervisor lost"
                        break
                self._k += 1
        finally:
            cpu1, wall1 = time.process_time(), time.perf_counter()
            self.side.apply([0.0] * len(self.joints))
            self.arm.disable()
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()
            self.monitor.stop(self._k, stop_reason)
            try:
                self.transport.send(self.tx.pack_stop(self._k, epoch=self._epoch()))
            except (OSError, EncbilatError):
                pass
        if batch:
            self._send_channel({"type": "samples", "columns": columns, "rows": batch},
                               droppable=True)
        return NodeResult(role=self.role, record=self.record.build(),
                          events=[e.to_dict() for e in self.monitor.events],
                          link=self.link_stats(), counters=dict(self.counters),
                          keys=self.keys_log,
                          extra={"stop_reason": stop_reason, "preroll_steps": pre,
                                 # Step k of this node started at t0_monotonic + k·T
                                 # (time.perf_counter, CLOCK_MONOTONIC on Linux): lets
                                 # two nodes' records be aligned in real time.
                                 "t0_monotonic": t0, "t0_wall": t0_wall,
                                 "rt_stats": self._rt_stats(executed, cpu1 - cpu0,
                                                            wall1 - wall0)})

    def _rt_stats(self, executed: int, cpu_s: float, wall_s: float) -> dict[str, Any]:
        """CPU use of the stepping phase: totals and per-phase CPU time of the loop thread.

        ``cpu_fraction`` is the process's CPU time (all threads) over the wall time of
        the stepping phase; ``phase_ns`` the loop thread's CPU time per phase: online
        (sense → current written), send (encrypt θ, τ̂_e for the peer, pack, send),
        refill, unmask (peer values), validation (packet check and group-element
        validation), rotation (slack slices), spin (busy wait before a deadline).
        """
        periods = max(1, executed)  # periods that ran (skipped ones did no work)
        return {"periods": periods, "skipped_periods": self.counters["skipped_periods"],
                "cpu_s": cpu_s, "wall_s": wall_s,
                "cpu_fraction": cpu_s / wall_s if wall_s > 0 else None,
                "spin_fraction": self.phase_ns["spin"] * 1e-9 / wall_s if wall_s > 0 else None,
                "phase_ns": dict(self.phase_ns), "pool_misses": self.counters["pool_misses"],
                "spin_us": round(self._spin_s * 1e6, 1),
                "wake_late_us": round(self._wake_late * 1e6, 1)}

    def _refill(self, next_step: int) -> None:
        """Top the randomizer pools up (what one period consumes) and count misses.

        Runs right after the current is written and the data sent; ``next_step`` is the
        step whose cross values the prepared pairs are for.
        """
        t0 = time.thread_time_ns()
        misses = 0
        for ctrl in self._pooled:
            ctrl.refill(next_step)
            misses += ctrl.pool_misses
        self.phase_ns["refill"] += time.thread_time_ns() - t0
        if misses > self._pool_misses_seen:
            # (rebuilt controllers start from zero again: only increases count)
            new = misses - self._pool_misses_seen
            self.counters["pool_misses"] += new
            self._pool_miss_events += 1
            if self._pool_miss_events <= _MAX_MISS_EVENTS:
                self._event("pool_miss", f"{new} randomizer(s) computed inside step "
                            f"{self._k}" + (" (further misses only counted)"
                                            if self._pool_miss_events == _MAX_MISS_EVENTS
                                            else ""))
        self._pool_misses_seen = misses

    def _wait_until(self, deadline: float) -> None:
        """Sleep on the socket until just before ``deadline``, then spin.

        Packets that arrive meanwhile are checked and pre-decrypted at once (off the
        critical path), so the step at ``deadline`` uses the peer's latest data.
        """
        fileno = self.transport.fileno if isinstance(self.transport, SocketTransport) else None
        fd = None
        if fileno is not None:
            try:
                fd = fileno()
            except (OSError, ValueError, AttributeError):
                fd = None
        if self._slack:
            self._slack_idle += 1
            if self._slack_idle >= _SLACK_STARVED:
                self._run_slack(deadline)  # one forced slice (see _run_slack)
        if deadline - time.perf_counter() > 0.002 and gc.get_count()[0] > 5000:
            gc.collect(0)  # idle time: a young-generation pass takes well under 1 ms
        while True:
            remaining = deadline - time.perf_counter() - self._spin_s
            if remaining <= 0:
                break
            if self._slack and self._run_slack(deadline - self._spin_s):
                # packets that came in meanwhile, without blocking; then more slices
                if fd is not None:
                    try:
                        readable, _, _ = select.select([fd], [], [], 0)
                    except (OSError, ValueError):
                        readable = []
                    if readable:
                        self._receive()
                continue
            t_sleep = time.perf_counter()
            if fd is not None:
                try:
                    readable, _, _ = select.select([fd], [], [], remaining)
                except (OSError, ValueError):
                    readable = []
                    time.sleep(min(remaining, 0.001))
            else:
                time.sleep(min(remaining, 0.001))
                readable = [True]
            if not readable and remaining < 0.001:
                # woke from the last sleep before the deadline: how late?
                self._note_wake(time.perf_counter() - t_sleep - remaining)
            if readable:
                self._receive()
        t_spin = time.thread_time_ns()
        while time.perf_counter() < deadline:
            pass
        self.phase_ns["spin"] += time.thread_time_ns() - t_spin

    def _note_wake(self, late_s: float) -> None:
        """Size the spin to the sleep's wake-up lateness (a slowly decaying maximum).

        The spin only has to cover how late a timed sleep wakes up; spinning longer
        burns CPU the other node and the kernel's packet processing need. Bounded by
        :data:`_SPIN_MIN_S` and the period's cap (0.4 ms or T/10).
        """
        self._wake_late = max(float(late_s), 0.98 * self._wake_late)
        self._spin_s = min(self._spin_cap, max(_SPIN_MIN_S, 1.5 * self._wake_late))

    def _epoch(self) -> int:
        return int(self._keypair.epoch) if self._keypair is not None else 0


def _resumable(ctrl: JointController) -> ResumableController:
    """The controller as one a node can hold and resume (both implementations are)."""
    if not isinstance(ctrl, ResumableController):
        raise ConfigError(f"controller {type(ctrl).__name__} cannot be held and resumed "
                          "(no state, peer_theta, restart)")
    return ctrl


class DeadlineMisses:
    """Deadline misses, counted one way (the ``deadline_misses`` counter and the record).

    A miss is a period whose current was not applied within it: each skipped period
    (a stall longer than a period; :meth:`skipped`) and each step whose current was
    written more than T after its deadline (:meth:`step`). The record's
    ``deadline_miss`` flag marks the steps that were late or came right after skipped
    periods.
    """

    def __init__(self, counters: Counter[str]) -> None:
        self._counters = counters
        self._after_skip = False

    def skipped(self, periods: int) -> None:
        """``periods`` periods were dropped; the next step is flagged."""
        self._counters["skipped_periods"] += periods
        self._counters["deadline_misses"] += periods
        self._after_skip = True

    def step(self, late: bool) -> bool:
        """One executed step (``late``: its current came after the period); its flag."""
        if late:
            self._counters["deadline_misses"] += 1
        flag = late or self._after_skip
        self._after_skip = False
        return flag


def _set_scheduler(priority: int | None, tid: int = 0) -> str | None:
    """SCHED_FIFO at ``priority`` for thread ``tid`` (0: the calling one; None: SCHED_OTHER).

    Returns None on success, else the reason (no permission, not Linux).
    """
    try:
        if priority is None:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        else:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return str(exc) or type(exc).__name__
    return None
