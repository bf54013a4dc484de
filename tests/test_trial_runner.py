"""Lock-step runner acceptance tests (plaintext), records, config validation."""

import json
import math
import threading

import numpy as np
import pytest

from encbilat.errors import ConfigError
from encbilat.trial import (
    SCENARIOS,
    TRIAL_COLUMNS,
    NodeRecord,
    TrialConfig,
    TrialRecord,
    compute_metrics,
    get_scenario,
    memory_pair,
    run_trial,
)

_cache: dict = {}


def _run(scenario: str, T: float):
    key = (scenario, T)
    if key not in _cache:
        _cache[key] = run_trial(TrialConfig(scenario=scenario, period_s=T))
    return _cache[key]


@pytest.mark.parametrize("T", [0.02, 0.001])
def test_free_motion_tracks_within_seed_bounds(T):
    m = _run("free-motion", T).metrics
    assert m["tracking_error_max_deg"]["yaw"] <= 1.0
    assert m["tracking_error_max_deg"]["pitch"] <= 2.0
    assert m["free_tau_f_max_nm"] <= 0.2
    assert m["deadline_misses"] == 0 and m["saturation_events"] == 0
    assert m["contact_force_residual_max_nm"] is None and m["sink_deg"] == 0.0
    assert m["quantization_error_max_a"] is None  # plaintext: no shadow
    json.dumps(m)


def test_faster_loop_tracks_better():
    for sc in ("free-motion", "hard-contact", "soft-contact"):
        slow, fast = _run(sc, 0.02).metrics, _run(sc, 0.001).metrics
        for ax in ("yaw", "pitch"):
            assert fast["tracking_error_rms_deg"][ax] < slow["tracking_error_rms_deg"][ax]
        assert fast["tracking_error_max_deg"]["yaw"] < slow["tracking_error_max_deg"]["yaw"]


@pytest.mark.parametrize("T", [0.02, 0.001])
def test_contact_force_is_mirrored_and_hardness_shows(T):
    hard, soft = _run("hard-contact", T).metrics, _run("soft-contact", T).metrics
    for m in (hard, soft):
        assert m["contact_steps"] > 0
        assert m["contact_tau_max_nm"] > 0.25
        assert m["contact_force_residual_max_nm"] < 0.1 * m["contact_tau_max_nm"]
    assert hard["sink_deg"] < 0.5
    assert 2.0 < soft["sink_deg"] <= 5.0
    assert soft["sink_deg"] > 10 * hard["sink_deg"]


def test_contact_torques_opposite_in_sign():
    rec = _run("hard-contact", 0.02).record
    c = rec["contact"] > 0
    tl, tf = rec["tau_l_yaw"][c], rec["tau_f_yaw"][c]
    big = np.abs(tf) > 0.1
    assert big.sum() > 50
    assert np.all(np.sign(tl[big]) == -np.sign(tf[big]))


def test_deterministic_and_csv_round_trip(tmp_path):
    cfg = TrialConfig(scenario="soft-contact", duration_s=2.0, seed=3)
    a, b = run_trial(cfg), run_trial(cfg)
    for col in TRIAL_COLUMNS:
        if not col.startswith("compute_ms"):
            np.testing.assert_array_equal(a.record[col], b.record[col])
    assert a.record.columns[: len(TRIAL_COLUMNS)] == list(TRIAL_COLUMNS)
    assert {"target_l_yaw", "contact", "sink_deg", "step"} <= set(a.record.columns)
    p = tmp_path / "trial.csv"
    a.record.to_csv(p)
    assert p.read_text().splitlines()[0].startswith(",".join(TRIAL_COLUMNS))
    back = TrialRecord.from_csv(p)
    assert back.columns == a.record.columns
    for col in a.record.columns:
        np.testing.assert_array_equal(back[col], a.record[col])
    np.testing.assert_allclose(
        compute_metrics(back)["tracking_error_max_deg"]["yaw"],
        a.metrics["tracking_error_max_deg"]["yaw"],
    )
    a.record.to_npz(tmp_path / "t.npz")
    np.testing.assert_array_equal(TrialRecord.from_npz(tmp_path / "t.npz")["t"], a.record["t"])
    node = a.nodes["follower"]
    node.to_csv(tmp_path / "n.csv")
    nb = NodeRecord.from_csv(tmp_path / "n.csv", role="follower")
    np.testing.assert_array_equal(nb["theta_yaw"], node["theta_yaw"])
    assert np.all(np.isnan(nb["jitter_ms"])) and nb["deadline_miss"].sum() == 0
    json.dumps(node.summary())
    json.dumps(a.record.summary())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"period_s": 0}, "period_s"),
        ({"period_s": -0.01}, "period_s"),
        ({"scenario": "moon-walk"}, "unknown scenario"),
        ({"mode": "quantum"}, "mode"),
        ({"overrides": {"block_stiffness": -5}}, "block_stiffness"),
        ({"overrides": {"hand_stiffness_yaw": -1}}, "hand_stiffness_yaw"),
        ({"overrides": {"no_such_field": 1}}, "unknown scenario field"),
        ({"duration_s": -1}, "duration_s"),
        ({"gamma_c": 0}, "gamma_c"),
    ],
)
def test_bad_config_fails_before_running(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        TrialConfig(**kwargs)


def test_encrypted_mode_fails_cleanly_before_any_step():
    # Whatever the state of the crypto package, a bad group name must be refused
    # before a single step runs (no progress callback).
    calls = []
    with pytest.raises(Exception) as info:
        run_trial(
            TrialConfig(mode="encrypted", group="no-such-group", duration_s=0.1),
            progress=calls.append,
        )
    assert calls == []
    assert "group" in str(info.value).lower() or "crypto" in str(info.value).lower()


def test_stop_progress_and_custom_endpoints():
    made = []

    def factory():
        made.append(1)
        return memory_pair()

    stop = threading.Event()
    seen = []

    def progress(f):
        seen.append(f)
        if f > 0.3:
            stop.set()

    res = run_trial(TrialConfig(duration_s=4.0), progress=progress, stop=stop, endpoints=factory)
    assert made == [1]
    assert 0 < len(res.record) < 200
    assert any(e["event"] == "stopped" for e in res.events)
    assert seen[-1] == 1.0


def test_lossy_endpoint_flags_stale_input():
    class Lossy:
        def __init__(self, inner):
            self.inner, self.k = inner, 0

        def send(self, step, msgs):
            if step % 5 != 4:
                self.inner.send(step, msgs)

        def recv(self):
            return self.inner.recv()

    def factory():
        a, b = memory_pair()
        return Lossy(a), Lossy(b)

    res = run_trial(TrialConfig(duration_s=1.0), endpoints=factory)
    assert res.metrics["stale_inputs"] == 2 * 10


def test_scenarios_registry():
    assert {"free-motion", "hard-contact", "soft-contact", "ident-static", "ident-velocity"} <= set(
        SCENARIOS
    )
    fm = get_scenario("free-motion")
    assert (
        fm.yaw_amplitude_deg,
        fm.yaw_freq_hz,
        fm.pitch_center_deg,
        fm.pitch_amplitude_deg,
        fm.pitch_freq_hz,
    ) == (30, 0.25, 45, 20, 0.2)
    assert get_scenario("hard-contact").block_stiffness >= 100


def test_realtime_factor_is_reported():
    m = _run("free-motion", 0.001).metrics
    assert m["realtime_factor"] is not None and m["realtime_factor"] > 0
    assert math.isfinite(m["compute_ms_mean"]["leader"])
