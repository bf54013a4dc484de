"""Φ structure, observers, pseudo-derivative, plaintext controller and factory."""

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete

from encbilat.control import (
    SEED_PITCH,
    SEED_YAW,
    ControllerParams,
    PeerMessage,
    PlainJointController,
    PseudoDerivative,
    build_side_controllers,
    controller_matrix,
    signal_bounds,
)
from encbilat.control.factory import SideKeys
from encbilat.control.interface import JointController
from encbilat.control.observers import dob_continuous, dob_discrete, rfob_continuous, rfob_discrete
from encbilat.control.plain import compile_phi
from encbilat.errors import ConfigError


@pytest.mark.parametrize("params", [SEED_YAW, SEED_PITCH], ids=["yaw", "pitch"])
@pytest.mark.parametrize("T", [0.02, 0.005, 0.001])
def test_phi_structure_entry_by_entry(params, T):
    phi = controller_matrix(params, T)
    assert phi.shape == (7, 11)
    a = (2 - params.g_p * T) / (2 + params.g_p * T)
    b = 2 * params.g_p / (2 + params.g_p * T)
    K, s = params.K_nom, params.J_nom / (2 * params.K_nom)
    Ad, Bd, Cd, Dd, _ = cont2discrete(tuple(dob_continuous(params)), T, method="bilinear")
    Ar, Br, Cr, Dr, _ = cont2discrete(tuple(rfob_continuous(params)), T, method="bilinear")
    exp = np.zeros((7, 11))
    exp[0, 5], exp[0, 6] = 1, -1
    exp[1, [0, 1, 5, 6]] = [-b, a, b, -b]
    exp[2, [2, 4, 7]] = [Ad[0, 0], Bd[0, 0], Bd[0, 1]]
    exp[3, [3, 4, 7, 10]] = [Ar[0, 0], Br[0, 0], Br[0, 1], Br[0, 2]]
    exp[4] = [
        -s * params.K_d * b,
        s * params.K_d * a,
        Cd[0, 0] / K,
        0,
        Dd[0, 0] / K,
        s * (params.K_p + params.K_d * b),
        -s * (params.K_p + params.K_d * b),
        Dd[0, 1] / K,
        -params.K_f / (2 * K),
        -params.K_f / (2 * K),
        0,
    ]
    exp[5, [2, 4, 7]] = [Cd[0, 0], Dd[0, 0], Dd[0, 1]]
    # fixed typo: the ω entry of the τ̂_e row is D_r2 (seed prints D_r3 there)
    exp[6, [3, 4, 7, 10]] = [Cr[0, 0], Dr[0, 0], Dr[0, 1], Dr[0, 2]]
    np.testing.assert_allclose(phi, exp, rtol=1e-12, atol=1e-15)
    assert phi[6, 7] != phi[6, 10]


def test_seed_presets_values():
    assert (SEED_YAW.J_nom, SEED_YAW.K_nom, SEED_YAW.K_p, SEED_YAW.K_d) == (1.37e-4, 0.5, 300, 300)
    assert (SEED_PITCH.J_nom, SEED_PITCH.K_nom, SEED_PITCH.K_p, SEED_PITCH.K_d) == (
        4.1e-5,
        0.5106,
        120,
        80,
    )
    for p in (SEED_YAW, SEED_PITCH):
        assert (p.K_f, p.g_p, p.g_d, p.g_r) == (1, 200, 100, 100)


def test_tustin_matches_scipy():
    for fn, cont in ((dob_discrete, dob_continuous), (rfob_discrete, rfob_continuous)):
        mine = fn(SEED_PITCH, 0.003)
        ref = cont2discrete(tuple(cont(SEED_PITCH)), 0.003, method="bilinear")
        for m, r in zip(mine, ref[:4]):
            np.testing.assert_allclose(m, r, rtol=1e-12)


def test_observer_dc_gains():
    # at DC: τ̂_d = K̄ i and τ̂_e = K̄ i − f
    d = dob_discrete(SEED_YAW, 0.02)
    r = rfob_discrete(SEED_YAW, 0.02)
    dc_d = d.C @ np.linalg.solve(np.eye(1) - d.A, d.B) + d.D
    dc_r = r.C @ np.linalg.solve(np.eye(1) - r.A, r.B) + r.D
    np.testing.assert_allclose(dc_d, [[SEED_YAW.K_nom, 0.0]], atol=1e-12)
    np.testing.assert_allclose(dc_r, [[SEED_YAW.K_nom, 0.0, -1.0]], atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"J_nom": -1.0}, "J_nom"),
        ({"K_p": 0.0}, "K_p"),
        ({"g_d": math.inf}, "g_d"),
        ({"K_nom": "x"}, "K_nom"),
    ],
)
def test_params_validation(kwargs, match):
    base = {"J_nom": 1e-4, "K_nom": 0.5, "K_p": 100.0, "K_d": 10.0}
    base.update(kwargs)
    with pytest.raises(ConfigError, match=match):
        ControllerParams(**base)


@pytest.mark.parametrize("T", [0.0, -0.01, math.nan, 2.0])
def test_bad_period(T):
    with pytest.raises(ConfigError, match="period"):
        controller_matrix(SEED_YAW, T)


def test_pseudo_derivative_tracks_ramp():
    T = 0.001
    pd = PseudoDerivative(200.0, T)
    w = [pd.step(0.5 * k * T) for k in range(200)]
    assert w[0] == 0.0
    assert abs(w[-1] - 0.5) < 1e-9
    a, b = (2 - 0.2) / 2.2, 400 / 2.2
    assert w[2] == pytest.approx(a * w[1] + b * 0.5 * T)


def test_plain_controller_is_phi_times_xi():
    phi = controller_matrix(SEED_YAW, 0.02)
    ctrl = PlainJointController(phi, "leader")
    assert isinstance(ctrl, JointController)
    rng = np.random.default_rng(1)
    x = np.zeros(5)
    tau_own = 0.0
    for _ in range(20):
        th_p, th_o, w, tp, f = rng.normal(size=5) * 0.1
        msg = ctrl.outgoing(th_o)
        assert msg.tau_e == pytest.approx(tau_own, rel=1e-12, abs=1e-15) and msg.theta == th_o
        ctrl.incoming(PeerMessage(th_p, tp))
        out = ctrl.step(th_o, w, f)
        xi = np.concatenate([x, [th_p, th_o, w, tp, tau_own, f]])
        psi = phi @ xi
        np.testing.assert_allclose(
            [out.current, out.tau_d, out.tau_e], psi[4:7], rtol=1e-12, atol=1e-15
        )
        assert math.isnan(out.delta) and out.compute_s >= 0
        x, tau_own = psi[:5], psi[6]
        np.testing.assert_allclose(ctrl.state, x, rtol=1e-12, atol=1e-15)


def test_plain_controller_requires_incoming_and_valid_inputs():
    phi = controller_matrix(SEED_YAW, 0.02)
    with pytest.raises(ConfigError, match="incoming"):
        PlainJointController(phi, "leader").step(0.0, 0.0, 0.0)
    with pytest.raises(ConfigError, match="shape"):
        PlainJointController(phi[:, :10], "leader")
    with pytest.raises(ConfigError, match="role"):
        PlainJointController(phi, "boss")


def test_factory_plain_and_encrypted_requirements():
    phis = {"yaw": controller_matrix(SEED_YAW, 0.02), "pitch": controller_matrix(SEED_PITCH, 0.02)}
    c = build_side_controllers("plain", "follower", phis)
    assert set(c) == {"yaw", "pitch"} and all(v.role == "follower" for v in c.values())
    with pytest.raises(ConfigError, match="mode"):
        build_side_controllers("fancy", "leader", phis)
    with pytest.raises(ConfigError, match="keys"):
        build_side_controllers("encrypted", "leader", phis)
    with pytest.raises(ConfigError, match="missing"):
        build_side_controllers("plain", "leader", {"yaw": phis["yaw"]}, joints=("yaw", "pitch"))
    # no joint list: the joints are phis' keys, in their order (any arm, not two joints)
    three = {"yaw": phis["yaw"], "shoulder": phis["pitch"], "elbow": phis["pitch"]}
    assert list(build_side_controllers("plain", "leader", three)) == ["yaw", "shoulder", "elbow"]
    with pytest.raises(ConfigError, match="at least one joint"):
        build_side_controllers("plain", "leader", {})
    assert "secret" not in repr(SideKeys(own=object(), peer_public=object())).lower()


def test_signal_bounds_cover_a_run():
    from encbilat.trial import TrialConfig, run_trial

    res = run_trial(TrialConfig(scenario="free-motion", duration_s=3.0, f_model="true"))
    from encbilat.plant import DEFAULT_ARM

    for ax, params in (("yaw", SEED_YAW), ("pitch", SEED_PITCH)):
        b = signal_bounds(params, 0.02, **DEFAULT_ARM.limits[ax].signal_bound_kwargs(f_max=2.0))
        assert b.shape == (11,) and np.all(b > 0)
        node = res.nodes["leader"]
        assert np.abs(node[f"theta_{ax}"]).max() <= b[6]
        assert np.abs(node[f"omega_{ax}"]).max() <= b[7]
        assert np.abs(node[f"i_cmd_{ax}"]).max() <= b[4]
    with pytest.raises(ConfigError, match="theta_range"):
        signal_bounds(SEED_YAW, 0.02, theta_range=(1.0, 0.0))


def test_compiled_phi_is_the_sum_over_nonzero_entries_bit_for_bit():
    # compile_phi replaces a per-entry loop summing c * xi_j left to right; the compiled
    # rows must give exactly those floats (the reference currents depend on it), for the
    # seed's Φ, a random dense Φ, and rows that are all zero or have one entry.
    rng = np.random.default_rng(7)
    sparse = np.zeros((7, 11))
    sparse[4, 6] = -2.5
    sparse[6, 0] = 1e-300
    for phi in (controller_matrix(SEED_YAW, 0.001), controller_matrix(SEED_PITCH, 0.02),
                rng.normal(size=(7, 11)) * 10.0 ** rng.integers(-6, 6, size=(7, 11)), sparse):
        fn = compile_phi(phi)
        for _ in range(50):
            xi = (rng.normal(size=11) * 10.0 ** rng.integers(-8, 4, size=11)).tolist()
            want = [sum([float(c) * xi[j] for j, c in enumerate(row) if c != 0.0])
                    for row in phi]
            got = fn(xi[:5], *xi[5:])
            assert got == want  # exact, not approximate


def test_compile_phi_refuses_a_bad_matrix():
    with pytest.raises(ConfigError, match="shape"):
        compile_phi(np.zeros((7, 10)))
    bad = np.zeros((7, 11))
    bad[0, 0] = math.nan
    with pytest.raises(ConfigError, match="nan or inf"):
        compile_phi(bad)


def test_plain_controller_phi_is_read_only():
    # ψ is compiled from Φ once: writing into Φ afterwards would silently not take effect
    ctrl = PlainJointController(controller_matrix(SEED_YAW, 0.02), "leader")
    with pytest.raises(ValueError):
        ctrl.phi[0, 0] = 1.0
