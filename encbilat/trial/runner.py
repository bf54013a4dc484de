"""The lock-step runner: leader and follower stepped in one process, as fast as possible.

Per step k, each side (:class:`SideCore`), exactly the seed's equations with zero-delay
θ and one-step-old τ̂_e:

1. read θ_k from its arm, ω_k by the pseudo-derivative, f̂_k = f̂(θ_k, ω_k);
2. ``msg = ctrl.outgoing(θ_k)`` per joint, sent through the side's
   :class:`~encbilat.link.peer.StepTransport`;
3. receive the peer's messages, ``ctrl.incoming(peer_msg)``;
4. ``out = ctrl.step(θ_k, ω_k, f̂_k)``; plant-side saturation of ``out.current``;
   ``arm.write_currents``; then both arms ``advance(T)``.

Plain mode is deterministic. Controllers are built (and in encrypted mode the overflow
check runs) before the first step.

Example:
    >>> from encbilat.trial import TrialConfig, run_trial
    >>> res = run_trial(TrialConfig(scenario="free-motion", duration_s=1.0, f_model="true"))
    >>> len(res.record), res.metrics["deadline_misses"]
    (50, 0)
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from encbilat.control.bilateral import controller_matrix, signal_bounds
from encbilat.control.factory import JOINTS, SideKeys, build_side_controllers
from encbilat.control.interface import (
    JointController,
    KeyedController,
    PeerMessage,
    PooledController,
    Role,
)
from encbilat.control.params import CONTROLLER_PARAMS, F_MAX
from encbilat.errors import ConfigError
from encbilat.link.peer import StepTransport, StepTransportPairFactory, memory_pair
from encbilat.node.side import Side, StepRow
from encbilat.plant.arm import DEFAULT_ARM, ArmParams, Joint, SimulatedArm
from encbilat.plant.driver import PREROLL_S, ArmDriver
from encbilat.plant.environment import Block
from encbilat.plant.nonlinear import FModel
from encbilat.plant.operator import (
    Chirp,
    Constant,
    CsvTrajectory,
    Hand,
    HoldAndPush,
    InteractiveTarget,
    Sine,
    Trajectory,
)
from encbilat.plant.terms import SpringTerm
from encbilat.record import NodeRecordBuilder, TrialRecord, scene_columns
from encbilat.trial.config import TrialConfig
from encbilat.trial.fhat import resolve_f_models
from encbilat.trial.ident import run_ident_trial
from encbilat.trial.metrics import compute_metrics
from encbilat.trial.result import TrialResult
from encbilat.trial.rotation import LockStepRotation
from encbilat.trial.scenario import Scenario

__all__ = [
    "CONTROLLER_PARAMS",
    "SideCore",
    "TrialResult",
    "build_scene",
    "run_trial",
]


class SideCore:
    """One side's lock-step period: a :class:`~encbilat.node.side.Side` plus phase timing.

    Args:
        role: "leader" or "follower".
        arm: any :class:`~encbilat.plant.ArmDriver`.
        controllers: joint name → JointController.
        f_hat: joint name → FModel used as f̂(θ, ω).
        period_s: T.
        g_p: joint name → pseudo-derivative cut-off.
        joints: the arm's joint names (default the seed's yaw, pitch).
    """

    def __init__(
        self,
        role: Role,
        arm: ArmDriver,
        controllers: dict[str, JointController],
        f_hat: dict[str, FModel],
        period_s: float,
        g_p: dict[str, float],
        joints: tuple[str, ...] = JOINTS,
    ) -> None:
        self.role = role
        self.arm = arm
        lim = arm.limits
        # Saturation at the rated current only: the lock-step trials reproduce the seed's
        # equations (tests/data/reference), which have no joint-range guard; the
        # real-time node adds it (same Side.limit, with angle limits).
        self.side = Side(
            role, arm, controllers, f_hat, period_s, g_p, joints=joints,
            current_max={j: lim[j].current_max for j in joints},
        )  # fmt: skip
        self.T = period_s
        self._last_peer: dict[str, PeerMessage] | None = None
        # encrypted controllers: randomizer pools refilled between steps (off the clock)
        self._refills = [c.refill for c in controllers.values()
                         if isinstance(c, PooledController)]  # fmt: skip
        first = next(iter(controllers.values()))
        # this side's own key epoch is in the record (0 in plaintext: no key)
        self._keyed = first if isinstance(first, KeyedController) else None
        self.sat: tuple[int, ...] = (0,) * len(joints)  # the last step's saturation flags
        #: CPU time (ns) per phase: online (outgoing + steps), unmask (incoming), refill
        self.phase_ns: dict[str, int] = {"online": 0, "unmask": 0, "refill": 0}

    def refill(self, next_step: int | None = None) -> None:
        """Between steps: top up the encrypted controllers' randomizer pools (no-op in plain).

        ``next_step`` is the step the next :meth:`sense` sends (its cross-value
        randomizers are prepared now).
        """
        if not self._refills:
            return  # plaintext: nothing to refill, and a CPU-clock read costs ~1 µs
        t0 = _cpu_ns()
        for fn in self._refills:
            fn(next_step)
        self.phase_ns["refill"] += _cpu_ns() - t0

    def sense(self, step: int | None = None) -> dict[str, PeerMessage]:
        """Read θ_k, compute ω_k and f̂_k, return the outgoing messages (θ_k, τ̂_e,k−1)."""
        self.side.sense()
        t0 = _cpu_ns()
        out = self.side.outgoing(step)
        self.phase_ns["online"] += _cpu_ns() - t0
        return out

    def actuate(self, step: int, peer: dict[str, PeerMessage] | None) -> tuple[Any, ...]:
        """Feed the peer's messages, step the controllers, limit and write the currents.

        ``peer`` None (nothing arrived) holds the last input and flags ``stale_input``.
        Returns the record row's values in :meth:`StepRow.columns` order (``sat`` keeps
        this step's saturation flags).
        """
        stale = 0
        if peer is None:
            peer = self._last_peer
            stale = 1
            if peer is None:
                raise ConfigError(
                    f"{self.role}: no peer message at step {step} (none ever received)"
                )
        self._last_peer = peer
        side = self.side
        t0 = _cpu_ns()
        side.incoming(peer)
        t1 = _cpu_ns()
        outs = side.control()
        self.phase_ns["unmask"] += t1 - t0
        self.phase_ns["online"] += _cpu_ns() - t1
        cmd = [o.current for o in outs]
        lim = side.limit(cmd)
        if lim.nonfinite:
            self.arm.disable()
            raise ConfigError(
                f"{self.role}: controller produced a non-finite current at step {step}"
            )
        side.apply(lim.applied)
        self.sat = lim.sat
        compute_s = 0.0
        for o in outs:
            compute_s += o.compute_s
        epoch = 0 if self._keyed is None else self._keyed.epoch
        # positional (NaN jitter, no deadline, plant-side state 0): cheaper than keywords
        return side.row_values(step, cmd, lim, outs, compute_s * 1e3, _NAN, 0, stale, 0, epoch)


def _motion(sc: Scenario, joint: Joint, name: str) -> float:
    """A scenario's per-joint motion field (``yaw_center_deg``...) if it has one for this
    joint, else the joint preset's :class:`~encbilat.plant.arm.JointMotion` default."""
    key = {"center_deg": f"{joint.name}_center_deg", "amplitude_deg":
           f"{joint.name}_amplitude_deg", "freq_hz": f"{joint.name}_freq_hz",
           "hand_stiffness": f"hand_stiffness_{joint.name}",
           "hand_damping": f"hand_damping_{joint.name}"}[name]  # fmt: skip
    v = getattr(sc, key, None)
    return float(getattr(joint.motion, name) if v is None else v)


def _trajectory(sc: Scenario, joint: Joint, first: bool, rng: random.Random) -> Trajectory:
    axis = joint.name
    center = math.radians(_motion(sc, joint, "center_deg"))
    amp = math.radians(_motion(sc, joint, "amplitude_deg"))
    freq = _motion(sc, joint, "freq_hz")
    kind = sc.trajectory
    if kind == "sine":
        return Sine(center, amp, freq)
    if kind == "chirp":
        return Chirp(center, amp, freq, sc.chirp_f1_hz, sc.duration_s)
    if kind == "interactive":
        return InteractiveTarget(center)
    if kind == "csv":
        if first:  # the CSV drives the first joint (the seed's yaw)
            return CsvTrajectory.from_csv(sc.csv_path, degrees=True)
        return Constant(center)
    # hold-and-push: only the block's axis moves and pushes; the other holds its center
    if axis != sc.block_axis:
        return Constant(center)
    hold = math.radians(sc.block_angle_deg)
    direction = 1.0 if hold >= center else -1.0
    return HoldAndPush(
        start=center, hold=hold, push=direction * sc.push_torque_nm, t_start=0.5,
        t_move=sc.move_s, t_push=sc.push_start_s, t_ramp=sc.push_ramp_s, t_hold=sc.push_hold_s,
        t_return=sc.move_s,
    )  # fmt: skip


@dataclass
class Scene:
    """The physical set-up of a teleoperation trial (two arms, hands per joint, block)."""

    leader_arm: SimulatedArm
    follower_arm: SimulatedArm
    hands: dict[str, Hand]
    block: Block | None


def build_scene(sc: Scenario, *, arm: ArmParams = DEFAULT_ARM, seed: int = 0) -> Scene:
    """Build the arms, the operator's hands and the follower's environment for a scenario."""
    if sc.environment != "free" and sc.block_axis not in arm.names:
        raise ConfigError(f"scenario.block_axis: {sc.block_axis!r} is not a joint of the arm "
                          f"{arm.name!r} (joints {list(arm.names)})")  # fmt: skip
    rng = random.Random(seed)
    theta0 = []
    hands: dict[str, Hand] = {}
    for n, joint in enumerate(arm.joints):
        traj = _trajectory(sc, joint, n == 0, rng)
        hands[joint.name] = Hand(
            traj, _motion(sc, joint, "hand_stiffness"), _motion(sc, joint, "hand_damping")
        )
        th0 = traj.sample(0.0)[0]
        if isinstance(traj, InteractiveTarget):
            traj._t_last = None  # sampling at 0 must not consume time
        theta0.append(th0)
    leader = SimulatedArm(arm, theta0=theta0)
    follower = SimulatedArm(arm, theta0=theta0)
    for axis, hand in hands.items():
        leader.attach(axis, hand)
        if sc.hand_noise_nm > 0:
            leader.attach(axis, _Tremor(sc.hand_noise_nm, rng.random()))
    block = None
    if sc.environment != "free":
        block_theta = math.radians(sc.block_angle_deg)
        center = math.radians(_motion(sc, arm.spec(sc.block_axis), "center_deg"))
        direction = 1 if block_theta >= center else -1
        block = Block(block_theta, sc.block_stiffness, sc.block_damping, direction,
                      "aluminum" if sc.environment == "hard" else "sponge")  # fmt: skip
        follower.attach(sc.block_axis, block)
    return Scene(leader, follower, hands, block)


class _Tremor:
    """Seeded band-limited hand tremor (a push term), deterministic per seed."""

    def __init__(self, amplitude: float, seed: float) -> None:
        self._rng = random.Random(seed)
        self.amplitude = amplitude
        self._value = 0.0

    def terms(self, t: float) -> Any:
        self._value = 0.98 * self._value + 0.2 * self._rng.gauss(0.0, self.amplitude)
        return SpringTerm(0.0, 0.0, 0.0, 0.0, self._value)


def _resolve_endpoints(
    endpoints: StepTransportPairFactory | tuple[StepTransport, StepTransport] | None,
) -> tuple[StepTransport, StepTransport]:
    if endpoints is None:
        return memory_pair()
    if callable(endpoints):
        pair = endpoints()
    else:
        pair = endpoints
    if not (isinstance(pair, tuple) and len(pair) == 2):
        raise ConfigError("endpoints: expected a factory returning (leader_ep, follower_ep)")
    return pair


_NAN = math.nan
# this thread's CPU clock (the phase timing); bound once, it runs several times a period
_cpu_ns = time.thread_time_ns


def _recv_step(ep: StepTransport, step: int) -> dict[str, PeerMessage] | None:
    """The peer's messages for ``step``: older ones are skipped; None if absent."""
    while True:
        got = ep.recv()
        if got is None:
            return None
        k, msgs = got
        if k == step:
            return msgs
        if k > step:  # from the future: cannot happen in lock-step; treat as current
            return msgs


def _make_keys(config: TrialConfig, group: Any = None) -> tuple[SideKeys, SideKeys]:
    import importlib

    try:
        crypto = importlib.import_module("encbilat.crypto")
    except ImportError as exc:
        raise ConfigError(f"mode 'encrypted' needs encbilat.crypto ({exc})") from exc
    if group is None:
        group = crypto.get_group(config.group)
    elif not isinstance(group, crypto.Group) or group.name != config.group:
        raise ConfigError(
            f"run_trial: group: expected a Group named {config.group!r} (config.group), "
            f"got {getattr(group, 'name', type(group).__name__)!r}"
        )
    kl = crypto.KeyPair.generate(group, epoch=0)
    kf = crypto.KeyPair.generate(group, epoch=0)
    return SideKeys(kl, kf.public), SideKeys(kf, kl.public)


def run_trial(
    config: TrialConfig,
    *,
    progress: Callable[[float], None] | None = None,
    stop: threading.Event | None = None,
    endpoints: StepTransportPairFactory | tuple[StepTransport, StepTransport] | None = None,
    arm: ArmParams | None = None,
    group: Any = None,
) -> TrialResult:
    """Run one trial to completion (or until ``stop`` is set).

    Args:
        config: the trial configuration (validated on construction).
        progress: called with the completed fraction (0…1) about every 1 %.
        stop: set it to end the trial early (the record keeps the steps run).
        endpoints: factory (or ready pair) of (leader, follower) endpoints; default
            in-memory.
        arm: the simulated arm (both arms alike): its joints, true physics, limits and
            controller presets; default the preset ``config.arm`` names.
        group: encrypted mode: an existing :class:`~encbilat.crypto.Group` named
            ``config.group`` to use instead of resolving the name (``safe-N`` names give
            a fresh prime each time; pass one group to compare runs bit for bit).

    Returns:
        :class:`TrialResult` with the merged record, metrics and events.

    Raises:
        ConfigError: invalid configuration (before any step runs).
        OverflowRiskError: encrypted mode with γ's that could overflow (before any step).
    """
    if not isinstance(config, TrialConfig):
        raise ConfigError(f"run_trial: expected a TrialConfig, got {type(config).__name__}")
    sc = config.resolved_scenario()
    if arm is None:
        arm = config.arm_params()
    if not isinstance(arm, ArmParams):
        raise ConfigError(f"run_trial: arm: expected ArmParams, got {type(arm).__name__}")
    if sc.is_ident:
        return run_ident_trial(config, progress=progress, stop=stop, arm=arm)
    T = config.period_s
    n = config.n_steps()
    joints = arm.names
    f_hat = resolve_f_models(config.f_model, arm)
    params = arm.controller_params
    phis = {j: controller_matrix(params[j], T) for j in joints}
    rotation: Any = None
    g_p = {j: params[j].g_p for j in joints}
    if config.mode == "encrypted":
        config.check_overflow(arm)  # refuse unsafe γ's before generating keys or stepping
        keys_l, keys_f = _make_keys(config, group)
        limits = arm.limits
        bounds = {
            j: signal_bounds(params[j], T, **limits[j].signal_bound_kwargs(f_max=F_MAX))
            for j in joints
        }
        kw: dict[str, Any] = dict(gamma_c=config.gamma_c, gamma_p=config.gamma_p,
                                  xi_bounds=bounds, shadow=config.shadow)  # fmt: skip
        ctrl_l = build_side_controllers("encrypted", "leader", phis, keys=keys_l,
                                        joints=joints, **kw)
        ctrl_f = build_side_controllers("encrypted", "follower", phis, keys=keys_f,
                                        joints=joints, **kw)
        if config.rotate_every_steps is not None:
            rotation = LockStepRotation(keys_l.own.group, config.rotate_every_steps,
                                        {"leader": ctrl_l, "follower": ctrl_f})  # fmt: skip
        del keys_l, keys_f  # the plant sides hold the secrets from here on
    else:
        if group is not None:
            raise ConfigError("run_trial: group is only meaningful in mode 'encrypted'")
        ctrl_l = build_side_controllers("plain", "leader", phis, joints=joints)
        ctrl_f = build_side_controllers("plain", "follower", phis, joints=joints)
    scene = build_scene(sc, arm=arm, seed=config.seed)
    ep_l, ep_f = _resolve_endpoints(endpoints)
    leader = SideCore("leader", scene.leader_arm, ctrl_l, f_hat, T, g_p, joints)
    follower = SideCore("follower", scene.follower_arm, ctrl_f, f_hat, T, g_p, joints)
    meta = {"period_s": T, "mode": config.mode, "scenario": sc.name}
    node_columns = StepRow.columns(joints)
    rec_l = NodeRecordBuilder("leader", node_columns, meta)
    rec_f = NodeRecordBuilder("follower", node_columns, meta)
    extras_rows: list[tuple[Any, ...]] = []
    events: list[dict[str, Any]] = [{"step": 0, "t": 0.0, "event": "start",
                                     "scenario": sc.name, "mode": config.mode}]  # fmt: skip
    hand_list = [scene.hands[j] for j in joints]
    block = scene.block
    block_idx = joints.index(sc.block_axis) if sc.block_axis in joints else 0
    sat_names = [f"{s}_{j}" for s in ("l", "f") for j in joints]
    arm_l, arm_f = scene.leader_arm, scene.follower_arm
    arm_l.enable()
    arm_f.enable()
    # Servo-on settling: both arms on their brakes while the observers converge
    # (unrecorded steps with negative numbers), then release at t = 0.
    n_pre = round(PREROLL_S / T)
    for arm_ in (arm_l, arm_f):
        arm_.set_brake(True)
    for k in range(-n_pre, 0):
        ml = leader.sense(k)
        mf = follower.sense(k)
        ep_l.send(k, ml)
        ep_f.send(k, mf)
        leader.actuate(k, _recv_step(ep_l, k))
        follower.actuate(k, _recv_step(ep_f, k))
        arm_l.advance(T)
        arm_f.advance(T)
        leader.refill(k + 1)
        follower.refill(k + 1)
    for arm_ in (arm_l, arm_f):
        arm_.set_brake(False)
        arm_.t = 0.0
    every = max(1, n // 100)
    in_contact = False
    sat_prev = (0,) * len(sat_names)
    wall0 = time.perf_counter()
    k = 0
    try:
        for k in range(n):
            if stop is not None and k % 16 == 0 and stop.is_set():
                events.append({"step": k, "t": k * T, "event": "stopped"})
                break
            if rotation is not None:
                for ev in rotation.before_step(k):
                    ev["t"] = k * T
                    events.append(ev)
            ml = leader.sense(k)
            mf = follower.sense(k)
            ep_l.send(k, ml)
            ep_f.send(k, mf)
            row_l = leader.actuate(k, _recv_step(ep_l, k))
            row_f = follower.actuate(k, _recv_step(ep_f, k))
            rec_l.append_row(row_l)
            rec_f.append_row(row_f)
            # the hand's target for this period is sampled inside advance(); record it after
            arm_l.advance(T)
            arm_f.advance(T)
            sink = 0.0
            contact = 0
            if block is not None:
                pen = block.penetration(follower.side.angle(block_idx))
                sink = math.degrees(pen)
                contact = 1 if pen > 0.0 else 0
                if contact != in_contact:
                    in_contact = bool(contact)
                    events.append({"step": k, "t": k * T,
                                   "event": "contact" if contact else "release"})  # fmt: skip
            push = 0.0
            targets = []
            for h in hand_list:
                tgt = h.last_target
                targets.append(tgt[0])
                push += tgt[2]
            extras_rows.append((*targets, push, contact, sink))
            sat = leader.sat + follower.sat
            if sat != sat_prev:
                if any(s and not p for s, p in zip(sat, sat_prev)):
                    events.append({"step": k, "t": k * T, "event": "saturation",
                                   "which": [n_ for n_, s, p in zip(sat_names, sat, sat_prev)
                                             if s and not p]})  # fmt: skip
                sat_prev = sat
            if progress is not None and k % every == 0:
                progress(k / n)
            leader.refill(k + 1)
            follower.refill(k + 1)
    finally:
        arm_l.disable()
        arm_f.disable()
    wall = time.perf_counter() - wall0
    node_l, node_f = rec_l.build(), rec_f.build()
    scene_cols = scene_columns(joints)
    if extras_rows:
        cols: list[Sequence[Any]] = list(zip(*extras_rows))
    else:
        cols = [[] for _ in scene_cols]
    extras = dict(zip(scene_cols, cols))
    trial_meta = {
        "scenario": sc.to_dict(),
        "config": config.to_dict(),
        "wall_s": wall,
        "realtime_factor": (len(node_l) * T / wall) if wall > 0 else None,
        # CPU time per side and phase over the whole trial (pre-roll included)
        "phase_ns": {"leader": dict(leader.phase_ns), "follower": dict(follower.phase_ns)},
        "phase_steps": n_pre + len(node_l),
        "block": None if block is None else {
            "axis": sc.block_axis, "theta_contact": block.theta_contact,
            "stiffness": block.stiffness, "direction": block.direction,
        },
    }  # fmt: skip
    trial_meta["joints"] = list(joints)
    trial_meta["arm"] = arm.name
    record = TrialRecord.from_nodes(node_l, node_f, extras, trial_meta, joints=joints)
    events.append({"step": len(node_l), "t": len(node_l) * T, "event": "end", "wall_s": wall})
    if progress is not None:
        progress(1.0)

    metrics = compute_metrics(record)
    metrics["realtime_factor"] = trial_meta["realtime_factor"]
    return TrialResult(record, metrics, events, config, {"leader": node_l, "follower": node_f})
