"""Simulated arm, driver protocol, environments, operators, f models."""

import math
import threading

import numpy as np
import pytest

from encbilat.errors import ConfigError, DriverError
from encbilat.plant import (
    DEFAULT_ARM,
    SEED_F_PITCH,
    SEED_F_YAW,
    TRUE_F_PITCH,
    TRUE_F_YAW,
    ArmDriver,
    Block,
    CableFrictionModel,
    Chirp,
    CsvTrajectory,
    GravityFrictionModel,
    Hand,
    HoldAndPush,
    InteractiveTarget,
    SimulatedArm,
    Sine,
    hard_block,
    model_from_json,
    soft_block,
)


def test_protocol_and_defaults():
    arm = SimulatedArm()
    assert isinstance(arm, ArmDriver)
    assert 8 <= DEFAULT_ARM.yaw.inertia / 1.37e-4 <= 10
    assert 8 <= DEFAULT_ARM.pitch.inertia / 4.1e-5 <= 10
    assert arm.limits.yaw.current_max == 2.6 and arm.limits.pitch.current_max == 4.7
    assert arm.limits.yaw.theta_max == pytest.approx(math.radians(120))
    assert arm.limits.pitch.theta_min == pytest.approx(math.radians(10))
    for j, nominal in ((DEFAULT_ARM.yaw, 0.5), (DEFAULT_ARM.pitch, 0.5106)):
        assert 0.01 <= abs(j.torque_constant / nominal - 1) <= 0.05


def test_write_requires_enable_and_saturates():
    arm = SimulatedArm()
    with pytest.raises(DriverError, match="enable"):
        arm.write_currents(0.1, 0.1)
    arm.enable()
    arm.write_currents(-5.0, 1.0)
    assert arm.saturated == (True, False)
    assert arm.applied_currents == (-2.6, 1.0)
    with pytest.raises(DriverError, match="non-finite"):
        arm.write_currents(math.nan, 0.0)
    assert arm.applied_currents == (0.0, 0.0)
    arm.disable()
    assert not arm.enabled and arm.applied_currents == (0.0, 0.0)


def test_encoder_quantization():
    arm = SimulatedArm(theta0=(0.123456789, 0.5))
    q = 2 * math.pi / 131072
    y, _ = arm.read_angles()
    assert abs(y - 0.123456789) <= q / 2
    assert abs(y / q - round(y / q)) < 1e-6


def test_constant_torque_accelerates_like_physics():
    # zero the nonlinear terms: θ(t) = K i t² / (2J)
    from encbilat.plant import ZERO_F

    params = DEFAULT_ARM.replace_joint("yaw", f=ZERO_F)
    arm = SimulatedArm(params)
    arm.enable()
    arm.write_currents(0.1, 0.0)
    arm.advance(0.1)
    (th, _), (w, _) = arm.true_state()
    J, K = params.yaw.inertia, params.yaw.torque_constant
    assert w == pytest.approx(K * 0.1 * 0.1 / J, rel=1e-9)
    assert th == pytest.approx(K * 0.1 * 0.01 / (2 * J), rel=0.01)


def test_static_equilibrium_with_model_current():
    arm = SimulatedArm(theta0=(0.3, math.radians(45)))
    arm.enable()
    th = arm.true_state()[0]
    iy = TRUE_F_YAW(th[0], 0.0) / DEFAULT_ARM.yaw.torque_constant
    ip = TRUE_F_PITCH(th[1], 0.0) / DEFAULT_ARM.pitch.torque_constant
    arm.write_currents(iy, ip)
    for _ in range(10):
        arm.advance(0.01)
    (y, p), _ = arm.true_state()
    assert y == pytest.approx(0.3, abs=1e-9) and p == pytest.approx(math.radians(45), abs=1e-9)


def test_end_stops_hold_the_joint():
    arm = SimulatedArm()
    arm.enable()
    arm.write_currents(2.6, 0.0)
    for _ in range(200):
        arm.advance(0.01)
    assert arm.true_state()[0][0] < math.radians(120) + 0.1


def test_blocks_and_sink():
    hard = hard_block(math.radians(20))
    soft = soft_block(math.radians(20))
    assert hard.stiffness >= 100 and soft.stiffness < 10
    push = 0.3
    pen_h = []
    for blk in (hard, soft):
        arm = SimulatedArm(
            DEFAULT_ARM.replace_joint("yaw", f=GravityFrictionModel()),
            theta0=(math.radians(20), math.radians(45)),
        )
        arm.attach("yaw", blk)
        arm.attach("yaw", Hand(Sine(0, 0, 0), 0.0, 0.0))
        arm.enable()
        arm.write_currents(
            push / DEFAULT_ARM.yaw.torque_constant,
            TRUE_F_PITCH(math.radians(45), 0) / DEFAULT_ARM.pitch.torque_constant,
        )
        for _ in range(300):
            arm.advance(0.01)
        th = arm.true_state()[0][0]
        pen_h.append(blk.penetration(th))
        assert blk.reaction(th) == pytest.approx(push, rel=0.02)
    assert pen_h[0] == pytest.approx(push / 300, rel=0.02)
    assert pen_h[1] == pytest.approx(push / 4, rel=0.02)
    with pytest.raises(ConfigError, match="stiffness"):
        Block(0.0, -1.0)
    with pytest.raises(ConfigError, match="hard"):
        hard_block(0.0, stiffness=50)


def test_trajectories():
    s = Sine(0.1, 0.5, 0.25)
    th, w, push = s.sample(1.0)
    assert th == pytest.approx(0.6) and abs(w) < 1e-12 and push == 0
    c = Chirp(0.0, 1.0, 0.1, 1.0, 10.0)
    assert c.sample(0.0)[1] == pytest.approx(2 * math.pi * 0.1)
    hp = HoldAndPush(
        start=0.0,
        hold=0.3,
        push=0.4,
        t_start=0.5,
        t_move=1.0,
        t_push=2.0,
        t_ramp=0.5,
        t_hold=1.0,
        t_return=1.0,
    )
    assert hp.sample(0.0) == (0.0, 0.0, 0.0)
    assert hp.sample(1.8)[0] == pytest.approx(0.3)
    assert hp.sample(3.0)[2] == pytest.approx(0.4)
    assert hp.sample(10.0)[0] == pytest.approx(0.0) and hp.sample(10.0)[2] == 0.0
    with pytest.raises(ConfigError, match="t_push"):
        HoldAndPush(start=0, hold=1, push=1, t_start=1, t_move=2, t_push=2)


def test_csv_trajectory(tmp_path):
    p = tmp_path / "traj.csv"
    p.write_text("t,theta,push\n0,0,0\n1,10,0.1\n2,10,0\n")
    tr = CsvTrajectory.from_csv(p, degrees=True)
    th, w, push = tr.sample(0.5)
    assert th == pytest.approx(math.radians(5)) and w == pytest.approx(math.radians(10))
    assert push == pytest.approx(0.05)
    with pytest.raises(ConfigError, match="increasing"):
        CsvTrajectory([0, 0], [0, 1])


def test_interactive_target_thread_safe():
    tgt = InteractiveTarget(0.0, max_speed=1.0)
    threads = [threading.Thread(target=tgt.set, args=(0.1 * i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    goal, _ = tgt.get()
    assert goal in {0.1 * i for i in range(8)}
    tgt.set(0.5, push=0.2)
    tgt.sample(0.0)
    th, w, push = tgt.sample(0.2)
    assert th == pytest.approx(0.2) and w == 1.0 and push == 0.2


def test_f_models_json_and_forms():
    for m in (TRUE_F_YAW, TRUE_F_PITCH, SEED_F_YAW, SEED_F_PITCH):
        assert model_from_json(m.to_json()) == m
        th, w = np.array([0.2, 0.5]), np.array([-0.3, 0.4])
        np.testing.assert_allclose(m.evaluate(th, w), [m(t, v) for t, v in zip(th, w)])
    # true friction is odd-symmetric
    for m in (TRUE_F_YAW, TRUE_F_PITCH):
        for w in (0.05, 0.5, 1.0):
            assert m(0.7, w) - m(0.7, 0.0) == pytest.approx(-(m(0.7, -w) - m(0.7, 0.0)))
    with pytest.raises(ConfigError, match="unknown form"):
        model_from_json('{"form": "magic"}')
    with pytest.raises(ConfigError, match="unknown coefficient"):
        model_from_json('{"form": "cable_friction", "zz": 1}')
    assert CableFrictionModel(a_c=1.0)(2.0, 0.0) == 2.0
