"""``scene_hz`` back-off: the live scene's update rate follows its slowest viewer.

Every viser frame reaches a browser through the relay (:mod:`server.viser_proxy`),
which queues the frames of each connection and sends them one by one. The age of the
oldest frame still waiting in a connection's queue is that client's **lag** (a client
that reads slowly — a busy tab, software WebGL, a thin link — lets its queue grow).
The relay reports it here every :data:`REPORT_INTERVAL_S` and after every send.

Policy (viser's messages are incremental scene-tree updates, so the relay may not drop
single frames of one client; the shared live scene pushes fewer frames instead):

* a client whose lag exceeds ``lag_high_s`` is *lagging*; while any client lags the
  rate halves, at most once per ``hold_s``, down to ``min_hz``;
* when no client has lagged for ``recover_s``, the rate doubles (at most once per
  ``hold_s``) until it is back at ``base_hz`` (the ``scene_hz`` setting);
* a client whose queue holds more than ``max_backlog_bytes`` is disconnected with
  1013 ("try again later") by the relay: viser's browser client reconnects and gets
  the whole scene afresh, instead of the server buffering without bound.

The state is served at ``GET /api/v1/scene`` (``rate_hz``, ``base_hz``, ``level``,
``lagging``, ``backoffs``, ``recoveries``, per-client lag).

Examples:
    >>> r = SceneRate(base_hz=40.0, min_hz=5.0, hold_s=0.0, recover_s=0.0)
    >>> r.report("c1", 2.0); r.rate_hz
    20.0
    >>> r.report("c1", 0.0); r.rate_hz
    40.0
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["REPORT_INTERVAL_S", "SceneRate"]

REPORT_INTERVAL_S = 0.25
"""How often the relay reports each connection's lag (s)."""


class SceneRate:
    """The live scene's push rate, lowered while a client lags (see the module docstring).

    Args:
        base_hz: the configured rate (``scene_hz``), also the ceiling.
        min_hz: the floor of the back-off.
        lag_high_s: a client lags when its oldest unsent frame is older than this.
        lag_low_s: ... and has caught up when its lag is below this.
        hold_s: least time between two rate changes.
        recover_s: how long no client may lag before the rate steps back up.
        max_backlog_bytes: the relay disconnects a client with more queued bytes.
        on_change: called with the new rate (Hz) on every change (e.g. sets
            ``Scene.feed_rate_hz``); exceptions propagate to the reporter.
        clock: monotonic clock (tests may substitute one).
    """

    def __init__(self, base_hz: float, *, min_hz: float = 2.0, lag_high_s: float = 0.5,
                 lag_low_s: float = 0.1, hold_s: float = 1.0, recover_s: float = 3.0,
                 max_backlog_bytes: int = 8 * 1024 * 1024,
                 on_change: Callable[[float], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(base_hz) and base_hz > 0):
            raise ValueError(f"base_hz must be > 0; got {base_hz!r}")
        if not (0 < min_hz <= base_hz):
            raise ValueError(f"min_hz must be in (0, base_hz]; got {min_hz!r}")
        if not (0 <= lag_low_s <= lag_high_s):
            raise ValueError("need 0 <= lag_low_s <= lag_high_s")
        self.base_hz, self.min_hz = float(base_hz), float(min_hz)
        self.lag_high_s, self.lag_low_s = float(lag_high_s), float(lag_low_s)
        self.hold_s, self.recover_s = float(hold_s), float(recover_s)
        self.max_backlog_bytes = int(max_backlog_bytes)
        self.on_change = on_change
        self._clock = clock
        self._lock = threading.Lock()
        self._lag: dict[str, float] = {}
        self._lagging: set[str] = set()
        self.level = 0
        """Back-off steps taken (the rate is ``base_hz / 2**level``, at least ``min_hz``)."""
        self.backoffs = 0
        self.recoveries = 0
        self.disconnects = 0
        self._last_change = -math.inf
        self._last_lag = -math.inf

    @property
    def rate_hz(self) -> float:
        """The current push rate (Hz)."""
        return max(self.min_hz, self.base_hz / (2 ** self.level))

    def report(self, client: str, lag_s: float) -> None:
        """Record ``client``'s current lag (s) and back off or recover accordingly."""
        now = self._clock()
        changed: float | None = None
        with self._lock:
            lag = float(lag_s) if math.isfinite(lag_s) else math.inf
            self._lag[client] = lag
            if lag > self.lag_high_s:
                self._lagging.add(client)
            elif lag < self.lag_low_s:
                self._lagging.discard(client)
            if self._lagging:
                self._last_lag = now
                if (self.rate_hz > self.min_hz and now - self._last_change >= self.hold_s):
                    self.level += 1
                    self.backoffs += 1
                    self._last_change, changed = now, self.rate_hz
            elif (self.level > 0 and now - self._last_lag >= self.recover_s
                  and now - self._last_change >= self.hold_s):
                self.level -= 1
                self.recoveries += 1
                self._last_change, changed = now, self.rate_hz
        if changed is not None and self.on_change is not None:
            self.on_change(changed)

    def release(self, client: str) -> None:
        """Forget a client that disconnected (it no longer holds the rate down)."""
        with self._lock:
            self._lag.pop(client, None)
            self._lagging.discard(client)

    def disconnected_for_backlog(self, client: str) -> None:
        """Count a client the relay closed because its queue grew too large."""
        with self._lock:
            self.disconnects += 1
        self.release(client)

    def state(self) -> dict[str, Any]:
        """Diagnostics: rate, level, counters and each connected client's lag (s)."""
        with self._lock:
            return {"rate_hz": self.rate_hz, "base_hz": self.base_hz, "min_hz": self.min_hz,
                    "level": self.level, "lagging": len(self._lagging),
                    "clients": len(self._lag), "backoffs": self.backoffs,
                    "recoveries": self.recoveries, "disconnects": self.disconnects,
                    "lag_s": {k: (v if math.isfinite(v) else None)
                              for k, v in sorted(self._lag.items())},
                    "lag_high_s": self.lag_high_s}
