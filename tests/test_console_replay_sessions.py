"""Replay sessions without a browser: cursor, clamping, owners, idle reaping, and that a
replay scene has no safety control (real viser scenes on loopback)."""

from __future__ import annotations

import numpy as np
import pytest

from server.scene_replay import ReplayLimit, ReplayManager, ReplaySession, ReplayTrack


def track(n: int = 50) -> ReplayTrack:
    t = np.arange(n) * 0.02
    return ReplayTrack(t, {"theta_l_yaw": np.sin(t), "theta_f_yaw": np.sin(t) - 0.01,
                           "theta_l_pitch": 0.5 + 0 * t, "theta_f_pitch": 0.6 + 0 * t,
                           "tau_f_yaw": 0.1 * t, "contact": (t > 0.5).astype(float)})


def test_session_cursor_pose_and_clamping() -> None:
    tr = track()
    s = ReplaySession({"id": 7, "config": {"scenario": "free-motion"}}, "alice", tr)
    try:
        assert s.scene._estop is None and s.scene._gizmo is None  # no safety control
        st = s.seek_time(0.51)
        k = st["index"]
        assert tr.t[k] == pytest.approx(0.52) or tr.t[k] == pytest.approx(0.5)
        assert st["pose"]["leader"]["yaw"] == pytest.approx(np.sin(tr.t[k]), abs=1e-12)
        assert st["pose"]["follower"]["tau_e_yaw"] == pytest.approx(0.1 * tr.t[k], abs=1e-12)
        assert st["pose"]["follower"]["contact"] is bool(tr.t[k] > 0.5)
        assert s.seek_index(10**6)["index"] == len(tr) - 1
        assert s.seek_time(-5.0)["index"] == 0
        assert s.allowed("alice", "viewer") and s.allowed("bob", "admin")
        assert not s.allowed("bob", "operator")
    finally:
        s.close()
    with pytest.raises(ValueError):
        ReplaySession({"id": 8}, "alice", ReplayTrack(np.zeros(0), {}))


def test_manager_reaps_idle_sessions_and_refuses_after_close() -> None:
    m = ReplayManager(max_sessions=2, idle_s=60.0)
    s = ReplaySession({"id": 1}, "alice", track())
    with m._lock:
        m._sessions[s.id] = s
    assert m.get(s.id) is s and len(m) == 1
    s.last_used -= 120.0  # unused for two minutes
    assert m.reap() == 1 and m.get(s.id) is None and len(m) == 0
    m.close_all()
    with pytest.raises(ReplayLimit):
        m.open(None, {"id": 1}, "alice")  # type: ignore[arg-type]
