"""Re-synchronizing the follower to the leader after a resume, at a bounded speed.

After an e-stop or a safe hold the two arms are apart (the follower held or sagged while
the operator moved the leader). Restarting bilateral control with the whole gap as
position error would snap the follower across it in a fraction of a second. Instead the
follower's plant side keeps its local position loop (the safe-hold controller) and moves
the loop's target from where the follower is to the leader's angle with a velocity- and
acceleration-limited profile; when the target has reached the leader and the arm has
followed it, bilateral control restarts bumplessly with an error of ≈ 0. The leader holds
meanwhile (gravity compensation, no force feedback) because the follower sends it no
data until the restart.

Documented limits (see docs/server.md, "E-STOP and resume"):

- :data:`RESYNC_MAX_SPEED_DEG_S` — the follower's joint speed stays below this during a
  re-synchronization (tested in tests/test_node_resync.py);
- the target itself cruises at :data:`RESYNC_CRUISE_FRACTION` of it and accelerates at
  most :data:`RESYNC_MAX_ACCEL_DEG_S2`, which leaves the position loop a tracking margin.

Example:
    >>> r = ResyncRamp(period_s=0.01)
    >>> x = r.step([0.2, 0.0], theta=[0.0, 0.0])   # first call: starts at the arm
    >>> [round(float(v), 3) for v in x]
    [0.0, 0.0]
    >>> for _ in range(400):
    ...     x = r.step([0.2, 0.0], theta=x)           # an arm that follows exactly
    >>> r.done, round(float(x[0]), 3)
    (True, 0.2)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "RESYNC_ARM_TOLERANCE_DEG",
    "RESYNC_CRUISE_FRACTION",
    "RESYNC_FOLLOW_FRACTION",
    "RESYNC_MAX_ACCEL_DEG_S2",
    "RESYNC_MAX_SPEED_DEG_S",
    "RESYNC_TOLERANCE_DEG",
    "ResyncRamp",
]

#: The follower's speed stays below this while it re-synchronizes (°/s).
RESYNC_MAX_SPEED_DEG_S = 45.0
#: The ramp target's cruise speed as a fraction of the maximum (tracking margin).
RESYNC_CRUISE_FRACTION = 0.75
#: The ramp target's largest acceleration (°/s²).
RESYNC_MAX_ACCEL_DEG_S2 = 120.0
#: A joint's target has caught the leader when within this of it (°) ...
RESYNC_TOLERANCE_DEG = 0.5
#: ... and the restart happens once every joint has and the arm is within this of the
#: leader (bilateral control closes the rest) (°).
RESYNC_ARM_TOLERANCE_DEG = 4.0
#: A joint whose target has caught the leader follows it at up to this fraction of the
#: maximum (the other joint may still be catching up).
RESYNC_FOLLOW_FRACTION = 0.85
_SETTLE_STEPS = 3  # consecutive steps within the tolerance before the restart


class ResyncRamp:
    """The moving hold target of a re-synchronization (one per resume).

    Args:
        period_s: the control period.
        max_speed_deg_s: the follower's documented speed limit; the target cruises at
            :data:`RESYNC_CRUISE_FRACTION` of it.
        max_accel_deg_s2: the target's acceleration limit.
        tolerance_deg: how close the target must be to the leader to count as synchronized.
        arm_tolerance_deg: how close the arm must be to the leader then.
    """

    def __init__(self, period_s: float, *, max_speed_deg_s: float = RESYNC_MAX_SPEED_DEG_S,
                 max_accel_deg_s2: float = RESYNC_MAX_ACCEL_DEG_S2,
                 tolerance_deg: float = RESYNC_TOLERANCE_DEG,
                 arm_tolerance_deg: float = RESYNC_ARM_TOLERANCE_DEG) -> None:
        if not (period_s > 0 and max_speed_deg_s > 0 and max_accel_deg_s2 > 0):
            raise ValueError("ResyncRamp: period, speed and acceleration must be > 0")
        self.period_s = float(period_s)
        self.cruise = math.radians(max_speed_deg_s) * RESYNC_CRUISE_FRACTION
        self.accel = math.radians(max_accel_deg_s2)
        self.tol = math.radians(tolerance_deg)
        self.arm_tol = math.radians(arm_tolerance_deg)
        self._x: np.ndarray | None = None
        self._v = np.zeros(2)
        self.follow = math.radians(max_speed_deg_s) * RESYNC_FOLLOW_FRACTION
        self._locked = np.zeros(2, dtype=bool)
        self._settled = 0
        self.steps = 0

    @property
    def done(self) -> bool:
        """True once target, arm and leader agree (the caller restarts bilateral control)."""
        return self._settled >= _SETTLE_STEPS

    @property
    def target(self) -> np.ndarray | None:
        """The current hold target (None before the first :meth:`step`)."""
        return None if self._x is None else self._x.copy()

    def step(self, peer: Sequence[float], theta: Sequence[float]) -> np.ndarray:
        """Advance one period towards the leader's angles ``peer``; returns the target.

        ``theta`` is the follower's measured angle (the first call starts there).
        """
        th = np.asarray(theta, dtype=float)
        goal = np.asarray(peer, dtype=float)
        if self._x is None:
            self._x = th.copy()
        T, a = self.period_s, self.accel
        err = goal - self._x
        # a joint that has caught the leader keeps following it (a little faster) while
        # the other catches up: the two joints' turnarounds need not coincide
        vmax = np.where(self._locked, self.follow, self.cruise)
        # brake in time to stop at the goal: v² ≤ 2 a |e|; speed and acceleration limited
        v_des = np.sign(err) * np.minimum(vmax, np.sqrt(2.0 * a * np.abs(err)))
        self._v = self._v + np.clip(v_des - self._v, -a * T, a * T)
        self._x = self._x + self._v * T
        self._locked |= np.abs(goal - self._x) <= self.tol
        self.steps += 1
        # every target has caught the leader once, and the arm is near it now (a leader
        # faster than the limit keeps a locked target behind: the arm test decides)
        ok = bool(np.all(self._locked) and np.all(np.abs(th - goal) <= self.arm_tol))
        self._settled = self._settled + 1 if ok else 0
        return self._x.copy()
