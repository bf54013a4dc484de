"""The 3D scene and the interactive target from the joint list (issue 12, "Proof"):
a three-joint arm's scene handles, its rebuild when a run with another arm starts, the
replay of a three-joint track, and the N-joint target command (real viser scenes on
loopback, real node processes over real UDP)."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from encbilat.errors import ConfigError
from encbilat.node.channel import parse_target, target_vector
from encbilat.node.pair import NodePair, pair_configs
from encbilat.plant.arm import DEFAULT_ARM
from encbilat.plant.kinematics import chain_forward
from encbilat.plant.presets import THREE_JOINT_ARM
from encbilat.trial.nodescene import make_sim_arm
from server.scene import Scene, default_T_world_base, telemetry_keys
from server.scene_feed import scene_telemetry
from server.scene_replay import ReplaySession, ReplayTrack, replay_columns
from server.scene_wire import ViserWireClient


def _q(axis: str, angle: float) -> list[float]:
    c, s = math.cos(angle / 2), math.sin(angle / 2)
    return {"y": [c, 0.0, s, 0.0], "z": [c, 0.0, 0.0, s]}[axis]


def _orientation(name: str, wxyz: list[float]) -> Any:
    return lambda m: (m["type"] == "SetOrientationMessage" and m["name"] == name
                      and np.allclose(m["wxyz"], wxyz, atol=1e-9))


def run(coro: Any) -> Any:
    return asyncio.run(asyncio.wait_for(coro, 30))


def test_three_joint_scene_poses_equal_the_given_angles() -> None:
    sc = Scene(port=0, arm=THREE_JOINT_ARM)
    th_l, th_f = (0.4, 0.7, 1.1), (-0.3, 0.5, 0.6)
    tel = {f"theta_{s}_{j}": v for s, th in (("l", th_l), ("f", th_f))
           for j, v in zip(THREE_JOINT_ARM.names, th)}
    tel |= {"tau_f_elbow": -0.2, "tau_l_shoulder": 0.1}
    assert set(tel) <= set(telemetry_keys(THREE_JOINT_ARM.names))
    try:
        async def go() -> list[dict]:
            url = f"ws://127.0.0.1:{sc.port}"
            async with ViserWireClient(url, headers=sc.relay_headers()) as c:
                await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
                assert sc.update(tel, force=True)
                root = "/arms/leader/yaw"
                await c.wait_for(_orientation(root, _q("z", 0.4)))
                await c.wait_for(_orientation(f"{root}/shoulder", _q("y", -0.7)))
                # the elbow bends below the upper arm: +θ about +y
                await c.wait_for(_orientation(f"{root}/shoulder/elbow", _q("y", 1.1)))
                await c.wait_for(lambda m: m["type"] == "SceneNodeUpdateMessage"
                                 and m["name"] == "/arms/follower/tau_label"
                                 and "elbow -0.200" in m["updates"].get("text", ""))
                return c.seen

        seen = run(go())
        names = {m.get("name") for m in seen}
        for arm in ("leader", "follower"):
            for part in ("/yaw", "/yaw/shoulder", "/yaw/shoulder/elbow",
                         "/yaw/shoulder/elbow/ee", "/yaw/shoulder/elbow/link",
                         "/tau_yaw_ring", "/yaw/tau_shoulder_ring",
                         "/yaw/shoulder/tau_elbow_ring"):
                assert f"/arms/{arm}{part}" in names, part
        assert sc.arms["leader"].joint_angles == th_l
        assert sc.arms["follower"].joint_angles == th_f
        assert sc.arms["follower"].tau_e == (0.0, 0.0, -0.2)
        # the frames' quaternions put the end effector where chain_forward says
        np.testing.assert_allclose(
            sc.arms["leader"].end_effector_world(),
            chain_forward(THREE_JOINT_ARM, th_l).tip + default_T_world_base("leader")[:3, 3])
        with pytest.raises(ConfigError, match="3 finite values"):
            sc.arms["leader"].joint_angles = (0.1, 0.2)
        assert "elbow" in sc._status_markdown()
    finally:
        sc.close()


def test_scene_rebuilds_its_arms_for_another_arm_and_drags_n_joints() -> None:
    sc = Scene(port=0)
    got: list[tuple[float, ...]] = []
    sc.on_target(lambda *th: got.append(th))
    try:
        assert sc.arms["leader"].joint_names == ("yaw", "pitch")
        sc.update({"theta_l_pitch": 0.9}, force=True)

        async def go() -> None:
            url = f"ws://127.0.0.1:{sc.port}"
            async with ViserWireClient(url, headers=sc.relay_headers()) as c:
                await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
                assert sc.set_arm(THREE_JOINT_ARM)
                await c.wait_for(lambda m: m["type"] == "RemoveSceneNodeMessage"
                                 and m["name"] == "/arms/leader/yaw/pitch")
                await c.wait_for(lambda m: m.get("name") == "/arms/leader/yaw/shoulder/elbow")
                # the gizmo is back on the new leader; a drag gives three angles
                want = (0.3, 0.8, 1.2)
                p = chain_forward(THREE_JOINT_ARM, want).tip + default_T_world_base("leader")[:3, 3]
                await c.send("TransformControlsDragStartMessage", name="/target", owner="")
                await c.send("TransformControlsUpdateMessage", name="/target",
                             wxyz=[1.0, 0.0, 0.0, 0.0], position=[float(v) for v in p], owner="")
                await c.send("TransformControlsDragEndMessage", name="/target", owner="")
                for _ in range(200):
                    if len(got) >= 2:
                        break
                    await asyncio.sleep(0.02)

        run(go())
        assert not sc.set_arm(THREE_JOINT_ARM)  # the same arm: nothing rebuilt
        assert sc.arms["leader"].joint_names == ("yaw", "shoulder", "elbow")
        # the seed's pitch value does not pose the new arm
        assert sc.arms["leader"].joint_angles[1] != 0.9
        assert len(got) >= 2 and all(len(t) == 3 for t in got)
        tip = chain_forward(THREE_JOINT_ARM, got[-1]).tip
        np.testing.assert_allclose(tip, chain_forward(THREE_JOINT_ARM, (0.3, 0.8, 1.2)).tip,
                                   atol=1e-6)  # an arm with a redundant joint: the point
        lo = [j.physics.theta_min for j in THREE_JOINT_ARM.joints]
        hi = [j.physics.theta_max for j in THREE_JOINT_ARM.joints]
        assert all(a <= v <= b for a, v, b in zip(lo, got[-1], hi))
        assert sc.set_arm(DEFAULT_ARM) and sc.arms["follower"].joint_names == ("yaw", "pitch")
    finally:
        sc.close()


def test_live_snapshot_keys_follow_the_runs_joints() -> None:
    snap = {"active": {"kind": "realtime", "theta_l_elbow": 1.0, "tau_f_elbow": 0.1,
                       "i_l_elbow": 2.0, "error_elbow": 0.0, "theta_f_yaw": math.nan}}
    out = scene_telemetry(snap)
    assert out["theta_l_elbow"] == 1.0 and out["tau_f_elbow"] == 0.1
    assert "i_l_elbow" not in out and "error_elbow" not in out and "theta_f_yaw" not in out


def test_replay_of_a_three_joint_track_poses_at_the_stored_angles() -> None:
    n = 60
    t = np.arange(n) * 0.02
    names = THREE_JOINT_ARM.names
    cols = {f"theta_{s}_{j}": 0.2 * (k + 1) + np.sin(t + k) * 0.1 + (0.01 if s == "f" else 0)
            for k, j in enumerate(names) for s in ("l", "f")}
    cols["theta_l_elbow"] = 1.0 + 0.3 * np.sin(t)
    cols["tau_f_elbow"] = 0.05 * t
    assert set(cols) <= set(replay_columns(names))
    tr = ReplayTrack(t, cols, names)
    run_row = {"id": 9, "config": {"scenario": "free-motion", "arm": "three-joint"}}
    s = ReplaySession(run_row, "alice", tr)
    try:
        st = s.seek_time(0.73)
        k = st["index"]
        assert st["joints"] == list(names)
        for arm, side in (("leader", "l"), ("follower", "f")):
            for j in names:
                assert st["pose"][arm][j] == pytest.approx(cols[f"theta_{side}_{j}"][k],
                                                           abs=1e-12)
        assert st["pose"]["follower"]["tau_e_elbow"] == pytest.approx(0.05 * t[k], abs=1e-12)
        assert s.scene.arms["leader"].joint_names == names
    finally:
        s.close()
    with pytest.raises(ValueError, match="joints"):  # a seed track for a three-joint run
        ReplaySession(run_row, "alice", ReplayTrack(t, {}))


def test_target_vector_and_command_validation() -> None:
    names = THREE_JOINT_ARM.names
    assert parse_target({"cmd": "target", "theta": [0.1, 0.5, 1.0]}, names) == [0.1, 0.5, 1.0]
    for bad in ([0.1, 0.5], [0.1, 0.5, math.nan], [0.1, 0.5, "x"], "abc", [True, 0.5, 1.0]):
        with pytest.raises(ConfigError, match="3 finite angles"):
            target_vector(bad, names)
    with pytest.raises(ConfigError, match="theta"):
        parse_target({"cmd": "target", "yaw": 0.1, "pitch": 0.5}, names)
    arm = make_sim_arm("leader", "interactive", {}, 0, arm=THREE_JOINT_ARM)
    with pytest.raises(ConfigError, match="3 finite angles"):
        arm.set_operator_target([0.1, 0.2])
    arm.set_operator_target([0.5, 0.8, 1.2])


def test_real_nodes_take_an_n_joint_target_and_refuse_a_bad_one(tmp_path: Path) -> None:
    cfgs = pair_configs(tmp_path, "ffdhe2048", mode="plain", arm="three-joint",
                        scenario="interactive", duration_s=30.0, watchdog_periods=50)
    with NodePair(cfgs, tmp_path) as pair:
        pair.leader.wait_step(100, timeout=30)
        pair.leader.send({"cmd": "target", "theta": [0.5, 0.9]})  # two angles, three joints
        ev = pair.leader.wait_event("bad_command", timeout=10)
        assert "expected 3 finite angles" in ev["detail"] and "elbow" in ev["detail"]
        pair.leader.send({"cmd": "target", "yaw": 0.5, "pitch": 0.9})  # the old form
        pair.leader.wait_for(lambda m: m.get("type") == "event" and m.get("kind")
                             == "bad_command" and m is not ev, 10, "second bad_command")
        pair.leader.send({"cmd": "target", "theta": [0.4, math.radians(45), 1.3]})
        start = pair.leader.wait_step(150, timeout=30)["step"]
        pair.leader.wait_step(start + 300, timeout=60)  # 3 s of the hand pulling
        pair.send_both({"cmd": "stop"})
        leader, _ = pair.wait_done(30)
    yaw, elbow = np.asarray(leader["theta_yaw"]), np.asarray(leader["theta_elbow"])
    assert elbow[0] == pytest.approx(math.radians(60.0), abs=0.02)
    assert elbow[-1] > elbow[0] + 0.05   # toward the dragged 1.3 rad
    assert yaw[-1] > yaw[0] + 0.1        # toward 0.4 rad
