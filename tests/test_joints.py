"""Joints are data: an arm is a list of joints; a three-joint arm and an added joint run.

Real components: the lock-step runner with simulated arms (plain and encrypted), the
remote-arm bridge over TCP on loopback.
"""

from __future__ import annotations

import math
import socket
import struct
import threading

import node_helpers
import numpy as np
import pytest

from encbilat.control.params import ControllerParams
from encbilat.errors import ConfigError, DriverError
from encbilat.plant import DEFAULT_ARM, THREE_JOINT_ARM, SimulatedArm, get_arm
from encbilat.plant.arm import Joint, JointMotion, JointPhysics
from encbilat.plant.nonlinear import GravityFrictionModel
from encbilat.plant.remote import PROTOCOL_VERSION, ArmServer, RemoteArmDriver
from encbilat.record import column_meta, trial_columns
from encbilat.trial import TrialConfig, run_trial

_WRIST_F = GravityFrictionModel(a_f=0.003, b_f=50.0, d_f=0.005)
WRIST = Joint(
    "wrist",
    JointPhysics(inertia=1.5e-4, torque_constant=0.25, current_max=2.0, f=_WRIST_F,
                 theta_min=math.radians(-60), theta_max=math.radians(60)),
    ControllerParams(J_nom=1.5e-5, K_nom=0.25, K_p=120.0, K_d=80.0),
    f_hat=_WRIST_F,  # its friction is known (else the follower sticks)
    motion=JointMotion(center_deg=0.0, amplitude_deg=15.0, freq_hz=0.25,
                       hand_stiffness=0.02, hand_damping=0.003),
)  # fmt: skip


def _check_run(rec, arm, max_err_deg: float) -> None:
    """Every joint's columns exist, the follower tracks the leader, currents in limits."""
    assert rec.columns[: len(trial_columns(arm.names))] == list(trial_columns(arm.names))
    for j in arm.names:
        for col in (f"theta_l_{j}", f"theta_f_{j}", f"i_l_{j}", f"tau_f_{j}", f"sat_f_{j}",
                    f"omega_l_{j}", f"f_hat_f_{j}", f"target_l_{j}"):
            assert col in rec, col
        imax = arm.joint(j).current_max
        for s in "lf":
            i = rec[f"i_{s}_{j}"]
            assert np.isfinite(i).all() and np.abs(i).max() <= imax + 1e-12
        lead, foll = np.degrees(rec[f"theta_l_{j}"]), np.degrees(rec[f"theta_f_{j}"])
        assert np.ptp(lead) > 2.0  # the operator really moved this joint
        assert np.abs(lead - foll).max() < max_err_deg, j


def test_seed_arm_is_data() -> None:
    assert DEFAULT_ARM.names == ("yaw", "pitch")
    assert DEFAULT_ARM.joint("yaw") is DEFAULT_ARM.yaw
    assert DEFAULT_ARM.controller_params["pitch"].K_p == 120.0
    assert DEFAULT_ARM.limits.names == ("yaw", "pitch")
    assert get_arm("three-joint") is THREE_JOINT_ARM
    with pytest.raises(ConfigError, match="three-joint"):
        get_arm("octopus")
    with pytest.raises(ConfigError, match="distinct"):
        DEFAULT_ARM.with_joint(Joint("yaw", WRIST.physics, WRIST.controller))
    with pytest.raises(ConfigError, match="lower-case identifier"):
        Joint("Wrist 2", WRIST.physics, WRIST.controller)


def test_simulated_arm_reads_and_writes_arrays() -> None:
    arm = SimulatedArm(THREE_JOINT_ARM)
    arm.enable()
    arm.write_currents(np.array([0.0, 10.0, -10.0]))
    assert arm.saturated == (False, True, True)
    assert arm.applied_currents == (0.0, 4.7, -3.0)
    th = arm.read_angles()
    assert isinstance(th, np.ndarray) and th.shape == (3,)
    with pytest.raises(DriverError, match="expected 3 currents"):
        arm.write_currents(np.zeros(2))


def test_three_joint_lockstep_plain() -> None:
    res = run_trial(TrialConfig(arm="three-joint", duration_s=6.0))
    _check_run(res.record, THREE_JOINT_ARM, max_err_deg=3.0)
    assert set(res.metrics["tracking_error_max_deg"]) == {"yaw", "shoulder", "elbow"}
    assert res.record.joints == ("yaw", "shoulder", "elbow")
    assert res.record.meta["arm"] == "three-joint"


def test_three_joint_lockstep_encrypted_passes_the_preflight() -> None:
    config = TrialConfig(arm="three-joint", mode="encrypted", duration_s=1.0)
    config.check_overflow()  # the three-joint parameters are safe at the default γ's
    res = run_trial(config)
    _check_run(res.record, THREE_JOINT_ARM, max_err_deg=3.0)
    assert res.metrics["quantization_error_max_a"] < 1e-9  # same currents as plaintext
    plain = run_trial(TrialConfig(arm="three-joint", duration_s=1.0))
    assert np.abs(res.record["i_f_elbow"] - plain.record["i_f_elbow"]).max() < 1e-9


def test_added_joint_runs_lockstep() -> None:
    arm = DEFAULT_ARM.with_joint(WRIST)
    res = run_trial(TrialConfig(duration_s=5.0), arm=arm)
    _check_run(res.record, arm, max_err_deg=3.0)
    # the seed's joints are unchanged by the extra one (joints are independent)
    seed = run_trial(TrialConfig(duration_s=5.0))
    for col in ("theta_f_yaw", "i_l_pitch", "tau_f_pitch"):
        assert np.array_equal(res.record[col], seed.record[col]), col


def test_column_meta_for_any_joint() -> None:
    m = {c["name"]: c for c in column_meta(["theta_l_elbow", "i_cmd_f_wrist", "tau_e_elbow",
                                            "sat_l_shoulder", "target_l_elbow"])}  # fmt: skip
    assert (m["theta_l_elbow"]["joint"], m["theta_l_elbow"]["side"]) == ("elbow", "leader")
    assert m["theta_l_elbow"]["display_unit"] == "°"
    assert (m["i_cmd_f_wrist"]["quantity"], m["i_cmd_f_wrist"]["joint"]) == ("i_cmd", "wrist")
    assert m["tau_e_elbow"]["quantity"] == "tau_e" and m["tau_e_elbow"]["joint"] == "elbow"
    assert m["sat_l_shoulder"]["kind"] == "flag"


def test_remote_arm_protocol_v2_three_joints() -> None:
    sim = SimulatedArm(THREE_JOINT_ARM)
    srv = ArmServer(sim, "127.0.0.1", 0)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        drv = RemoteArmDriver(*srv.address)
        assert drv.limits.names == ("yaw", "shoulder", "elbow")
        assert drv.limits["elbow"].current_max == 3.0
        drv.enable()
        drv.write_currents(np.array([0.1, 9.0, -0.2]))
        assert drv.saturated == (False, True, False)
        assert sim.applied_currents == (0.1, 4.7, -0.2)
        drv.advance(0.02)
        assert np.array_equal(drv.read_angles(), sim.read_angles())
        angles = drv.step(np.zeros(3), 0.02)
        assert angles.shape == (3,)
        drv.close()
        # a v1 client (hello 'H') is refused with a clear error
        with socket.create_connection(srv.address, timeout=2.0) as s:
            s.sendall(b"H")
            assert s.recv(1) == b"\x01"
            (n,) = struct.unpack(">H", s.recv(2))
            msg = s.recv(n).decode()
            assert "v1" in msg and f"v{PROTOCOL_VERSION}" in msg
    finally:
        srv.close()


def test_remote_driver_refuses_a_v1_bridge() -> None:
    # a v1 bridge: answers only 'H' (two joints) and rejects the unknown v2 hello
    lst = socket.create_server(("127.0.0.1", 0))

    def v1_bridge() -> None:
        conn, _ = lst.accept()
        with conn:
            op = conn.recv(1)
            if op != b"H":
                msg = f"unknown opcode {op!r}".encode()
                conn.sendall(b"\x01" + struct.pack(">H", len(msg)) + msg)

    t = threading.Thread(target=v1_bridge, daemon=True)
    t.start()
    try:
        with pytest.raises(DriverError, match="does not speak protocol v2"):
            RemoteArmDriver(*lst.getsockname()[:2])
    finally:
        t.join(5)
        lst.close()


def test_data_payload_carries_2n_values_and_v1_is_refused() -> None:
    from encbilat.link import LinkConfig, LinkReceiver, LinkSender, new_link_secret
    from encbilat.link.packet import VERSION, PacketType, packet_length

    assert VERSION == 2
    secret = new_link_secret()
    cfg = LinkConfig(session_id=bytes(range(16)), mode="plain", joints=3)
    assert packet_length(PacketType.DATA, cfg) == 39 + 8 * 6 + 32
    tx, rx = LinkSender(secret, cfg, "leader"), LinkReceiver(secret, cfg, "follower")
    data = tx.pack_data(5, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], epoch=0)
    pkt = rx.accept(data)
    assert pkt is not None and pkt.payload.values == (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    with pytest.raises(ConfigError, match="6 values"):
        tx.pack_data(6, [0.0] * 4, epoch=0)
    old = bytearray(tx.pack_data(7, [0.0] * 6, epoch=0))
    old[0] = 1  # a version-1 (two-joint) packet
    assert rx.accept(bytes(old)) is None
    assert rx.rejections["version"] == 1
    assert rx.last_rejection is not None and "version 1" in rx.last_rejection
    # a two-joint session's packet does not fit a three-joint session
    two = LinkSender(secret, LinkConfig(session_id=bytes(range(16)), mode="plain"), "leader")
    assert rx.accept(two.pack_data(8, [0.0] * 4, epoch=0)) is None
    assert rx.rejections["length"] == 1


def _check_realtime(leader, follower, arm, n_steps: int) -> None:
    """Real node records: every joint's columns, tracking, currents within limits."""
    for rec in (leader, follower):
        assert rec.joints == arm.names
        assert rec.meta["stop_reason"] in ("duration reached", "peer stopped")
        # ran to the end, in order (a stalled machine may skip periods: counted, not run)
        steps = np.asarray(rec["step"])
        assert (np.diff(steps) > 0).all() and steps[-1] >= n_steps - 10, steps[-1]
        link = rec.meta["link"]
        assert link["accepted"] >= 10
        assert sum(v for k, v in link.items() if k != "accepted") == 0, link
        for j in arm.names:
            i = rec[f"i_{j}"]
            assert np.isfinite(i).all()
            assert np.abs(i).max() <= arm.joint(j).current_max + 1e-12
    # The follower follows on every joint, the added one included: its angle, against
    # the leader's at the same instants, moves with it. (Correlation and range, not a
    # degree bound: on this shared host periods get skipped under load, which widens
    # the error but not the shape; the seed's degree bounds are tests/test_node_realtime.)
    tl, tf = node_helpers.wall_times(leader), node_helpers.wall_times(follower)
    inside = (tf >= tl[0]) & (tf <= tl[-1])
    # only where the follower ran the bilateral loop (a stall makes it hold: safety)
    inside &= np.asarray(follower["safety_state"]) == node_helpers.RUN_CODE
    assert inside.sum() >= 20, f"the follower ran the loop for {inside.sum()} steps only"
    for j in arm.names:
        lead = np.interp(tf[inside], tl, leader[f"theta_{j}"])
        foll = follower[f"theta_{j}"][inside]
        assert np.ptp(lead) > math.radians(2.0), j  # the operator moved this joint
        assert np.corrcoef(lead, foll)[0, 1] > 0.8, (j, int(inside.sum()))
        assert np.ptp(foll) > 0.5 * np.ptp(lead), j


@pytest.mark.parametrize("which", ["three-joint", "added-joint"])
def test_realtime_nodes_run_the_joint_list(tmp_path, which: str) -> None:
    from encbilat.plant.presets import arm_to_dict

    if which == "three-joint":
        arm, spec = THREE_JOINT_ARM, "three-joint"
    else:
        arm = DEFAULT_ARM.with_joint(WRIST)
        spec = arm_to_dict(arm)  # an arm that is no preset travels as data
    # plain mode and T = 20 ms (the seed's period): headroom on a busy host; the
    # encrypted three-joint controllers are covered by the lock-step test above
    cfgs = node_helpers.pair_configs(tmp_path, node_helpers.fresh_group_json(128),
                                     duration_s=3.0, period_s=0.02, arm=spec,
                                     mode="plain")  # fmt: skip
    with node_helpers.NodePair(cfgs, tmp_path) as pair:
        leader, follower = pair.wait_done(90)
    _check_realtime(leader, follower, arm, 150)


def test_arm_as_data_round_trips_and_is_validated() -> None:
    from encbilat.plant.presets import arm_from_dict, arm_to_dict

    arm = DEFAULT_ARM.with_joint(WRIST)
    back = arm_from_dict(arm_to_dict(arm))
    assert back == arm
    bad = arm_to_dict(arm)
    del bad["joints"][2]["controller"]
    with pytest.raises(ConfigError, match=r"arm.joints\[2\]: missing field 'controller'"):
        TrialConfig(arm=bad)


def test_readme_adding_an_arm_example_runs() -> None:
    import contextlib
    import io
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    section = text[text.index("### Adding an arm"):]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m, "README: no python block under 'Adding an arm'"
    ns: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(m.group(1), "README.md", "exec"), ns)  # our own README, verbatim
    assert ns["arm"].names == ("yaw", "pitch", "wrist")
    assert 0.0 <= float(out.getvalue()) < 3.0  # the wrist's follower tracks its leader
    assert ns["node_arm"]["joints"][2]["name"] == "wrist"
