"""Encrypted-mode acceptance of the lock-step runner (seed §V, issue 3).

Every encrypted run is compared with the plaintext run of the same scenario and seed:
the applied currents must agree within 1e-12 A at every step (the quantization error
at γ = 1e16 with a 128-bit group is ~1e-15…1e-14 A).
"""

from __future__ import annotations

import numpy as np
import pytest

from encbilat.errors import ConfigError, OverflowRiskError
from encbilat.trial import TRIAL_COLUMNS, TrialConfig, memory_pair, run_trial

CURRENTS = ("i_l_yaw", "i_f_yaw", "i_l_pitch", "i_f_pitch")
_cache: dict = {}


def _run(scenario: str, mode: str, group: str = "safe-128", duration_s: float | None = None):
    key = (scenario, mode, group, duration_s)
    if key not in _cache:
        _cache[key] = run_trial(
            TrialConfig(scenario=scenario, mode=mode, group=group, duration_s=duration_s)
        )
    return _cache[key]


def _max_current_diff(a, b) -> float:
    assert len(a.record) == len(b.record)
    return max(float(np.max(np.abs(a.record[c] - b.record[c]))) for c in CURRENTS)


def test_free_motion_encrypted_tracks_within_seed_bounds():
    res = _run("free-motion", "encrypted")
    m = res.metrics
    assert res.config.period_s == 0.02  # the seed's T with the seed's gains
    assert m["steps"] == 600
    assert m["tracking_error_max_deg"]["yaw"] <= 1.0
    assert m["tracking_error_max_deg"]["pitch"] <= 2.0
    assert m["free_tau_f_max_nm"] <= 0.2
    assert m["deadline_misses"] == 0 and m["saturation_events"] == 0
    assert m["contact_force_residual_max_nm"] is None and m["sink_deg"] == 0.0
    # the encrypted controller really ran: compute time recorded, key epoch 0 throughout
    assert m["compute_ms_mean"]["leader"] > 0 and m["compute_ms_mean"]["follower"] > 0
    assert np.all(res.record["key_epoch_l"] == 0) and np.all(res.record["key_epoch_f"] == 0)


def test_free_motion_encrypted_equals_plaintext_within_1e12():
    enc, plain = _run("free-motion", "encrypted"), _run("free-motion", "plain")
    diff = _max_current_diff(enc, plain)
    assert diff < 1e-12
    # the currents are not trivially zero: the comparison is meaningful
    assert max(float(np.max(np.abs(plain.record[c]))) for c in CURRENTS) > 0.01
    q = enc.metrics["quantization_error_max_a"]
    assert q is not None and 0.0 < q < 1e-12
    # δ is reported per step for both sides and axes (shadow on by default)
    for col in ("delta_l_yaw", "delta_f_yaw", "delta_l_pitch", "delta_f_pitch"):
        d = enc.record[col]
        assert np.all(np.isfinite(d)) and np.max(np.abs(d)) < 1e-12
    assert plain.metrics["quantization_error_max_a"] is None


@pytest.mark.parametrize("scenario", ["hard-contact", "soft-contact"])
def test_contact_encrypted_mirrors_force_and_matches_plaintext(scenario):
    enc, plain = _run(scenario, "encrypted"), _run(scenario, "plain")
    m = enc.metrics
    assert m["contact_steps"] > 0
    assert m["contact_tau_max_nm"] > 0.25
    assert m["contact_force_residual_max_nm"] < 0.1 * m["contact_tau_max_nm"]
    rec = enc.record
    c = rec["contact"] > 0
    tl, tf = rec["tau_l_yaw"][c], rec["tau_f_yaw"][c]
    big = np.abs(tf) > 0.1
    assert big.sum() > 50
    assert np.all(np.sign(tl[big]) == -np.sign(tf[big]))  # τ̂_e,l ≈ −τ̂_e,f
    if scenario == "hard-contact":
        assert m["sink_deg"] < 0.5  # aluminum barely yields
    else:
        assert 2.0 < m["sink_deg"] <= 5.0  # the sponge sinks, within the seed's 5°
    assert _max_current_diff(enc, plain) < 1e-12
    assert 0.0 < m["quantization_error_max_a"] < 1e-12
    assert abs(m["sink_deg"] - plain.metrics["sink_deg"]) < 1e-6


def test_short_ffdhe2048_run_agrees_with_plaintext():
    enc = _run("free-motion", "encrypted", group="ffdhe2048", duration_s=1.0)
    plain = _run("free-motion", "plain", duration_s=1.0)
    assert len(enc.record) == 50
    assert _max_current_diff(enc, plain) < 1e-12
    q = enc.metrics["quantization_error_max_a"]
    assert q is not None and 0.0 < q < 1e-12
    assert enc.record.meta["config"]["group"] == "ffdhe2048"


def test_encrypted_record_has_the_trial_columns():
    rec = _run("free-motion", "encrypted").record
    assert rec.columns[: len(TRIAL_COLUMNS)] == list(TRIAL_COLUMNS)
    assert np.all(np.diff(rec["t"]) > 0)


def test_overflowing_gamma_fails_before_anything_runs():
    calls = {"progress": 0, "endpoints": 0}

    def progress(_f: float) -> None:
        calls["progress"] += 1

    def endpoints():
        calls["endpoints"] += 1
        return memory_pair()

    cfg = TrialConfig(scenario="free-motion", mode="encrypted", group="safe-128", gamma_c=1e30)
    with pytest.raises(OverflowRiskError) as info:
        run_trial(cfg, progress=progress, endpoints=endpoints)
    msg = str(info.value)
    assert "Φ[" in msg and "ξ[" in msg  # names the offending entry
    assert "γ_c=1e+30" in msg and "safe-128" in msg and "fix" in msg.lower()
    assert calls == {"progress": 0, "endpoints": 0}
    # the same refusal is available up front, and it is a ValueError for callers
    with pytest.raises(ValueError):
        cfg.check_overflow()


def test_group_override_must_match_the_config():
    from encbilat.crypto import get_group

    cfg = TrialConfig(mode="encrypted", group="safe-128", duration_s=0.1)
    with pytest.raises(ConfigError, match="safe-128"):
        run_trial(cfg, group=get_group("safe-96"))
    with pytest.raises(ConfigError, match="encrypted"):
        run_trial(TrialConfig(duration_s=0.1), group=get_group("safe-128"))
