"""The Viser scene, driven and observed through viser's own websocket protocol.

No browser: :class:`server.scene_wire.ViserWireClient` speaks the subprotocol, decodes
the zstd/msgpack frames and sends the client → server messages viser's JS client
would send (gizmo drag, button click).
"""

from __future__ import annotations

import asyncio
import math
import queue
import socket
import threading

import numpy as np
import pytest

from encbilat.errors import ConfigError
from encbilat.plant.kinematics import PITCH_RANGE_RAD, YAW_RANGE_RAD, forward
from server.scene import Scene, default_T_world_base
from server.scene_wire import VISER_SUBPROTOCOL, ViserWireClient, decode_server_frame


def _q(axis: str, angle: float) -> list[float]:
    c, s = math.cos(angle / 2), math.sin(angle / 2)
    return {"y": [c, 0.0, s, 0.0], "z": [c, 0.0, 0.0, s]}[axis]


def _pose_is(name: str, wxyz: list[float]):
    def pred(m: dict) -> bool:
        return (
            m["type"] == "SetOrientationMessage"
            and m["name"] == name
            and np.allclose(m["wxyz"], wxyz, atol=1e-9)
        )

    return pred


def _node_update(name: str, key: str, check):
    def pred(m: dict) -> bool:
        return (
            m["type"] == "SceneNodeUpdateMessage"
            and m["name"] == name
            and key in m["updates"]
            and check(m["updates"][key])
        )

    return pred


@pytest.fixture(scope="module")
def scene():
    sc = Scene(port=0, max_rate_hz=60.0)
    yield sc
    sc.close()


def _url(scene: Scene) -> str:
    return f"ws://127.0.0.1:{scene.port}"


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30))


def test_initial_scene_has_both_arms_gizmo_and_estop(scene):
    async def go():
        async with ViserWireClient(_url(scene), headers=scene.relay_headers()) as c:
            assert c.subprotocol == VISER_SUBPROTOCOL
            await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            return c.seen

    seen = run(go())
    names = {m.get("name") for m in seen}
    for arm in ("leader", "follower"):
        for part in ("", "/yaw", "/yaw/pitch", "/yaw/pitch/ee", "/yaw/pitch/link", "/label"):
            assert f"/arms/{arm}{part}" in names
    labels = {m["props"]["text"] for m in seen if m["type"] == "LabelMessage"}
    assert {"Leader", "Follower"} <= labels
    gizmo = [m for m in seen if m["type"] == "TransformControlsMessage"]
    assert [g["name"] for g in gizmo] == ["/target"]
    buttons = [m for m in seen if m["type"] == "GuiButtonMessage"]
    assert [(b["props"]["label"], b["props"]["color"]) for b in buttons] == [("E-STOP", "red")]
    # Bases at the documented default poses.
    base_pos = {
        m["name"]: m["position"]
        for m in seen
        if m["type"] == "SetPositionMessage" and m["name"] in ("/arms/leader", "/arms/follower")
    }
    assert base_pos["/arms/leader"] == pytest.approx(default_T_world_base("leader")[:3, 3])
    assert base_pos["/arms/follower"] == pytest.approx(default_T_world_base("follower")[:3, 3])


def test_posture_follows_telemetry(scene):
    tel = {
        "theta_l_yaw": 0.5,
        "theta_l_pitch": 0.6,
        "theta_f_yaw": -0.4,
        "theta_f_pitch": 0.3,
    }

    async def go():
        async with ViserWireClient(_url(scene), headers=scene.relay_headers()) as c:
            await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            assert scene.update(tel, force=True)
            await c.wait_for(_pose_is("/arms/leader/yaw", _q("z", 0.5)))
            await c.wait_for(_pose_is("/arms/leader/yaw/pitch", _q("y", -0.6)))
            await c.wait_for(_pose_is("/arms/follower/yaw", _q("z", -0.4)))
            await c.wait_for(_pose_is("/arms/follower/yaw/pitch", _q("y", -0.3)))
            # Missing keys keep their previous value: only the follower yaw changes.
            assert scene.update({"theta_f_yaw": 0.1}, force=True)
            await c.wait_for(_pose_is("/arms/follower/yaw", _q("z", 0.1)))
        # A late joiner gets the current posture in the replayed state.
        async with ViserWireClient(_url(scene), headers=scene.relay_headers()) as c2:
            await c2.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            await c2.wait_for(_pose_is("/arms/leader/yaw/pitch", _q("y", -0.6)))
            await c2.wait_for(_pose_is("/arms/follower/yaw", _q("z", 0.1)))

    run(go())
    assert scene.arms["leader"].joint_angles == (0.5, 0.6)
    assert scene.arms["follower"].joint_angles == (0.1, 0.3)
    # The pitch-frame quaternion really puts the end effector where forward() says.
    arm = scene.arms["leader"]
    np.testing.assert_allclose(
        arm.end_effector_world(),
        forward(0.5, 0.6) + default_T_world_base("leader")[:3, 3],
    )


def test_torques_contact_sink_and_status(scene):
    scene.set_environment("soft", block_angle_rad=0.3, sink_deg=0.0)

    async def go():
        async with ViserWireClient(_url(scene), headers=scene.relay_headers()) as c:
            await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            sponge0 = await c.wait_for(_node_update("/env/rot/sponge", "scale", lambda v: True))
            t0 = sponge0["updates"]["scale"][1]
            scene.update(
                {
                    "tau_f_yaw": -0.4,
                    "tau_f_pitch": 0.2,
                    "contact": True,
                    "sink_deg": 4.0,
                    "safety": "RUNNING",
                    "epoch_l": 3,
                    "epoch_f": 5,
                    "fingerprint_l": "ab12cd34ef56ab12cd34",
                    "fingerprint_f": "0011223344556677",
                },
                force=True,
            )
            ring = await c.wait_for(
                _node_update("/arms/follower/tau_yaw_ring", "scale", lambda v: v[0] > 0.1)
            )
            assert ring["updates"]["scale"][0] == pytest.approx(0.03 + 0.25 * 0.4)
            await c.wait_for(
                _node_update("/arms/follower/tau_yaw_ring", "color", lambda v: v[2] > v[0])
            )  # negative torque → blue
            await c.wait_for(
                _node_update(
                    "/arms/follower/tau_label", "text", lambda t: "-0.400" in t and "+0.200" in t
                )
            )
            await c.wait_for(
                _node_update(
                    "/arms/follower/yaw/pitch/ee", "color", lambda v: list(v) == [255, 30, 30]
                )
            )  # contact highlighted
            sponge = await c.wait_for(
                _node_update("/env/rot/sponge", "scale", lambda v: v[1] < t0 - 1e-3)
            )
            r_mid = 0.5 * (0.35 + 1.15) * 0.3
            assert t0 - sponge["updates"]["scale"][1] == pytest.approx(r_mid * math.radians(4.0))
            md = await c.wait_for(
                lambda m: (
                    m["type"] == "GuiUpdateMessage"
                    and "epoch 5" in str(m["updates"].get("_markdown", ""))
                )
            )
            content = md["updates"]["_markdown"]
            assert "RUNNING" in content and "ab12cd34ef56ab12" in content
            assert "ab12cd34ef56ab12cd34" not in content  # fingerprints are shortened
            scene.set_status("SAFE_HOLD", {"leader": 4}, {})
            await c.wait_for(
                lambda m: (
                    m["type"] == "GuiUpdateMessage"
                    and "⚠ SAFE_HOLD" in str(m["updates"].get("_markdown", ""))
                    and "epoch 4" in str(m["updates"].get("_markdown", ""))
                )
            )

    run(go())
    scene.set_environment("hard", block_angle_rad=0.3)
    assert scene.arms["follower"].contact is True


def test_update_is_rate_limited():
    sc = Scene(port=0, max_rate_hz=0.001, default_arms=True)
    try:
        assert sc.update({"theta_l_yaw": 0.2}) is True
        # Next push would be allowed only 1000 s later: dropped, but state is kept.
        assert sc.update({"theta_l_yaw": 0.3}) is False
        assert sc.arms["leader"].joint_angles[0] == 0.2
        assert sc.update({}, force=True) is True
        assert sc.arms["leader"].joint_angles[0] == 0.3
    finally:
        sc.close()


def test_drag_target_reaches_trial_queue(scene):
    """Gizmo drag → IK → on_target → queue → the (stand-in) running trial."""
    trial_targets: queue.Queue[tuple[float, float]] = queue.Queue()
    received: list[tuple[float, float]] = []
    stop = threading.Event()

    def trial_loop() -> None:  # the interactive operator consuming targets
        while not stop.is_set():
            try:
                received.append(trial_targets.get(timeout=0.05))
            except queue.Empty:
                continue

    worker = threading.Thread(target=trial_loop, daemon=True)
    worker.start()
    cb = scene.on_target(lambda yaw, pitch: trial_targets.put((yaw, pitch)))
    leader_T = default_T_world_base("leader")
    want = (0.7, math.radians(40.0))
    p_world = forward(*want) + leader_T[:3, 3]
    outside = np.array([-0.3, -0.0001, -1.0]) + leader_T[:3, 3]  # unreachable

    async def go():
        async with ViserWireClient(_url(scene), headers=scene.relay_headers()) as c:
            await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            await c.send("TransformControlsDragStartMessage", name="/target", owner="")
            await c.send(
                "TransformControlsUpdateMessage",
                name="/target",
                wxyz=[1.0, 0.0, 0.0, 0.0],
                position=[float(v) for v in p_world],
                owner="",
            )
            await c.send(
                "TransformControlsUpdateMessage",
                name="/target",
                wxyz=[1.0, 0.0, 0.0, 0.0],
                position=[float(v) for v in outside],
                owner="",
            )
            await c.send("TransformControlsDragEndMessage", name="/target", owner="")
            # On release the gizmo snaps onto the clamped, reachable target.
            snapped = forward(YAW_RANGE_RAD[0], PITCH_RANGE_RAD[0]) + leader_T[:3, 3]
            await c.wait_for(
                lambda m: (
                    m["type"] == "SetPositionMessage"
                    and m["name"] == "/target"
                    and np.allclose(m["position"], snapped, atol=1e-9)
                )
            )

    try:
        run(go())
        for _ in range(200):
            if len(received) >= 3:
                break
            stop.wait(0.05)
    finally:
        stop.set()
        worker.join(5)
        scene._target_cbs.remove(cb)
    assert len(received) >= 3
    assert received[0] == pytest.approx(want, abs=1e-9)
    clamped = (YAW_RANGE_RAD[0], PITCH_RANGE_RAD[0])
    assert received[1] == pytest.approx(clamped, abs=1e-9)
    assert received[-1] == pytest.approx(clamped, abs=1e-9)  # "end" phase repeats it
    assert scene.last_target == pytest.approx(clamped)


def test_estop_button_stops_the_trial(scene):
    stopped = threading.Event()
    cb = scene.on_estop(stopped.set)

    async def go():
        async with ViserWireClient(_url(scene), headers=scene.relay_headers()) as c:
            button = await c.wait_for(lambda m: m["type"] == "GuiButtonMessage")
            assert not stopped.is_set()
            await c.send("GuiUpdateMessage", uuid=button["uuid"], updates={"value": True})
            await asyncio.get_running_loop().run_in_executor(None, stopped.wait, 10)

    try:
        run(go())
    finally:
        scene._estop_cbs.remove(cb)
    assert stopped.is_set()


def test_failing_callback_does_not_break_others(scene):
    hits: list[str] = []

    def bad() -> None:
        raise RuntimeError("consumer bug")

    done = threading.Event()
    scene.on_estop(bad)
    scene.on_estop(lambda: (hits.append("ok"), done.set()))
    try:
        scene._fire_estop()
    finally:
        scene._estop_cbs.clear()
    assert hits == ["ok"]


def test_loopback_only_and_bad_arguments():
    with pytest.raises(ConfigError, match="loopback"):
        Scene(host="0.0.0.0")
    with pytest.raises(ConfigError, match="max_rate_hz"):
        Scene(max_rate_hz=0.0)
    with pytest.raises(ConfigError, match="port"):
        Scene(port=70000)


def test_add_arm_validation_and_environment_validation(scene):
    with pytest.raises(ConfigError, match="already exists"):
        scene.add_arm("leader", np.eye(4), "again")
    with pytest.raises(ConfigError, match="4x4"):
        scene.add_arm("third", np.eye(3), "x")
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ConfigError, match="rotation matrix"):
        scene.add_arm("third", bad, "x")
    with pytest.raises(ConfigError, match="kind must be one of"):
        scene.set_environment("jelly")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="sink_deg"):
        scene.set_environment("soft", 0.0, -1.0)
    with pytest.raises(ConfigError, match="finite"):
        scene.update({"theta_l_yaw": float("nan")})


def test_close_frees_port():
    sc = Scene(port=0)
    port = sc.port
    sc.close()
    sc.close()  # idempotent
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", port))
    finally:
        s.close()


def test_decode_rejects_truncated_frames():
    with pytest.raises(ValueError, match="too short"):
        decode_server_frame(b"\x00" * 8)
    with pytest.raises(ValueError, match="truncated"):
        decode_server_frame((10).to_bytes(8, "little") + (99).to_bytes(8, "little") + b"x")


def test_feed_thread_polls_source_and_stops_on_close():
    sc = Scene(port=0)
    frames = iter([{"theta_f_yaw": 0.2 * k} for k in range(1, 6)])
    calls: list[int] = []

    def source():
        calls.append(1)
        return next(frames, None)

    try:
        sc.start_feed(source, rate_hz=60.0)
        with pytest.raises(ConfigError, match="already running"):
            sc.start_feed(source)

        async def go():
            async with ViserWireClient(_url(sc), headers=sc.relay_headers()) as c:
                await c.wait_for(_pose_is("/arms/follower/yaw", _q("z", 1.0)))

        run(go())
    finally:
        sc.close()
    n = len(calls)
    threading.Event().wait(0.1)
    assert len(calls) == n  # the feed thread has stopped
    assert sc.arms["follower"].joint_angles[0] == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="rate_hz"):
        Scene.start_feed(sc, source, rate_hz=120.0)
