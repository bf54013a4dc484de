"""Archived runs replayed in the 3D scene, in scenes of their own.

Design (see docs/server.md, "3D replay"): every replay is a **separate**
:class:`~server.scene.Scene` — its own loopback viser server with its own per-process
access key, built with ``controls=False`` (no E-STOP button, no drag gizmo, no callback
to the supervisor) — relayed read-only under ``/viser-replay/<id>/`` behind the console
login. So a replay cannot touch the live scene or a running trial: it shares no scene
object, no handle and no callback with them, and a viewer may replay while an operator
runs a trial.

* :class:`ReplayTrack` — the stored samples a replay needs (angles, τ̂e, contact,
  sink), read chunk by chunk from the archive (:func:`server.crud.iter_sample_chunks`),
  only those columns, full resolution.
* :class:`ReplaySession` — one scene posed at one sample (its *cursor*); the console
  moves the cursor (scrub, play, pause, speed and step run in the browser, which sends
  ``PUT /api/v1/replays/<id>/cursor``); :meth:`ReplaySession.state` reads the pose back
  from the scene's arm handles.
* :class:`ReplayManager` — the app's sessions: bound to the principal that opened them,
  at most ``max_sessions`` at once, closed after ``idle_s`` without use, on ``DELETE``
  and at shutdown.

Examples:
    >>> import numpy as np
    >>> tr = ReplayTrack(np.array([0.0, 0.01, 0.02]), {"theta_l_yaw": np.array([0, .1, .2])})
    >>> tr.index_at(0.012), tr.frame(2)["theta_l_yaw"]
    (1, 0.2)
"""

from __future__ import annotations

import hmac
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from encbilat.plant.arm import DEFAULT_ARM, ArmParams
from server import crud
from server.scene import Scene, joint_keys
from server.scene_feed import arm_of, contact_of, environment_of

if TYPE_CHECKING:
    import sqlite_utils

    from server.scene import Scene

__all__ = ["REPLAY_COLUMNS", "ReplayLimit", "ReplayManager", "ReplaySession", "ReplayTrack",
           "replay_columns"]

log = logging.getLogger("encbilat.server.replay")

def replay_columns(joints: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Stored columns a replay of an arm with these joints draws: ``theta_l_<j>``,
    ``theta_f_<j>``, ``tau_l_<j>``, ``tau_f_<j>`` per joint (rad, Nm), ``contact`` (0/1)
    and ``sink_deg``; plus ``t``."""
    return (*joint_keys(joints), "contact", "sink_deg")


REPLAY_COLUMNS: tuple[str, ...] = replay_columns(DEFAULT_ARM.names)
"""The replay's columns for the seed arm (:func:`replay_columns` of yaw, pitch)."""


class ReplayLimit(Exception):
    """Too many replays open, or a run too long to replay (the message says which)."""


def _f(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


class ReplayTrack:
    """A run's stored samples for the scene: ``t`` (s) and :func:`replay_columns` of
    its joints.

    Args:
        t: sample times (s), non-decreasing.
        cols: column → values (same length as ``t``); missing columns are NaN.
        joints: the run's joint names (default the seed's yaw, pitch).
    """

    def __init__(self, t: npt.ArrayLike, cols: Mapping[str, npt.ArrayLike],
                 joints: tuple[str, ...] = DEFAULT_ARM.names) -> None:
        self.t = np.asarray(t, dtype=np.float64).reshape(-1)
        self.joints = tuple(joints)
        self.columns = replay_columns(self.joints)
        n = self.t.shape[0]
        self.cols: dict[str, np.ndarray] = {}
        for c in self.columns:
            v = cols.get(c)
            arr = np.full(n, np.nan) if v is None else np.asarray(v, dtype=np.float64)
            if arr.shape != (n,):
                raise ValueError(f"column {c!r} has {arr.shape} values, t has {n}")
            self.cols[c] = arr

    @classmethod
    def from_archive(cls, db: sqlite_utils.Database, run_id: int, *,
                     max_rows: int = 2_000_000,
                     joints: tuple[str, ...] = DEFAULT_ARM.names) -> ReplayTrack:
        """Read the run's samples (only the replay's columns of ``joints``) from the
        archive.

        Raises:
            ReplayLimit: the run has more than ``max_rows`` samples.
        """

        ts: list[np.ndarray] = []
        wanted = replay_columns(joints)
        parts: dict[str, list[np.ndarray]] = {c: [] for c in wanted}
        rows = 0
        for columns, arr in crud.iter_sample_chunks(db, run_id):
            rows += arr.shape[0]
            if rows > max_rows:
                raise ReplayLimit(f"run {run_id} has more than {max_rows} samples; the 3D "
                                  "replay holds at most that many (replay_max_rows)")
            idx = {c: i for i, c in enumerate(columns)}
            ts.append(np.asarray(arr[:, idx["t"]], dtype=np.float64))
            for c in wanted:
                parts[c].append(np.asarray(arr[:, idx[c]], dtype=np.float64) if c in idx
                                else np.full(arr.shape[0], np.nan))
        if not ts:
            return cls(np.zeros(0), {}, joints)
        return cls(np.concatenate(ts), {c: np.concatenate(v) for c, v in parts.items()},
                   joints)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def index_at(self, t: float) -> int:
        """The index of the stored sample nearest to time ``t`` (clamped to the run)."""
        n = len(self)
        if n == 0:
            raise ValueError("the run has no samples")
        i = int(np.searchsorted(self.t, t))
        if i <= 0:
            return 0
        if i >= n:
            return n - 1
        return i if self.t[i] - t < t - self.t[i - 1] else i - 1

    def frame(self, i: int) -> dict[str, Any]:
        """Sample ``i`` as scene telemetry (non-finite values left out) plus ``t``."""
        out: dict[str, Any] = {"t": float(self.t[i])}
        for c in self.columns:
            v = float(self.cols[c][i])
            if math.isfinite(v):
                out[c] = bool(v >= 0.5) if c == "contact" else v
        return out


class ReplaySession:
    """One replay: its own read-only scene posed at the cursor (see the module docstring).

    Args:
        run: the run's row (``id``, ``config``, ``period_s``).
        owner: the principal's name (only it, or an admin, may use the session).
        track: the stored samples.
        scene_factory: builds the scene (``Scene`` by default).
    """

    def __init__(self, run: Mapping[str, Any], owner: str, track: ReplayTrack, *,
                 scene_factory: Callable[..., Scene] | None = None) -> None:
        if len(track) == 0:
            raise ValueError(f"run {run.get('id')} has no stored samples to replay")
        self.id = secrets.token_urlsafe(16)
        self.run_id = int(run["id"])
        self.owner = owner
        self.track = track
        self.created = time.time()
        self.last_used = time.monotonic()
        self._lock = threading.Lock()
        self.index = 0
        self._env = environment_of(run.get("config") or {})
        self._contact_of = contact_of
        self.arm: ArmParams = arm_of(run.get("config") or {})
        if self.arm.names != track.joints:
            raise ValueError(f"run {self.run_id}: the track's joints {list(track.joints)} are "
                             f"not its arm's {list(self.arm.names)}")
        if scene_factory is None:
            scene_factory = Scene
        self.scene = scene_factory(host="127.0.0.1", port=0,
                                   label=f"encbilat replay · run {self.run_id}",
                                   controls=False, max_rate_hz=60.0)
        try:
            self.scene.set_arm(self.arm)  # the archived run's arm, from its config
            env = self._env
            if env and env["kind"] != "free" and env["axis"] == "yaw":
                self.scene.set_environment(env["kind"], env["angle_rad"])
            self.scene.set_status("REPLAY")
            self._cursor_md = self.scene.server.gui.add_markdown(self._cursor_text(0))
            self.seek_index(0)
        except Exception:
            self.scene.close()
            raise

    @property
    def url(self) -> str:
        """Where the browser loads this replay's scene (through the relay)."""
        return f"/viser-replay/{self.id}/"

    def _cursor_text(self, i: int) -> str:
        return (f"**Replay of run {self.run_id}** (read-only)  \n"
                f"t = {self.track.t[i]:.3f} s · sample {i + 1} of {len(self.track)}")

    def allowed(self, name: str, role: str) -> bool:
        """May principal ``name`` (role ``role``) use this session? (owner or admin)."""
        return role == "admin" or hmac.compare_digest(name.encode(), self.owner.encode())

    def seek_index(self, i: int) -> dict[str, Any]:
        """Pose the scene at stored sample ``i`` (clamped); returns :meth:`state`."""
        with self._lock:
            i = max(0, min(int(i), len(self.track) - 1))
            tel = self.track.frame(i)
            if "contact" not in tel:
                # no stored contact flag (older runs): derive it from the follower's angle
                c = self._contact_of(self._env, tel)
                if c is not None:
                    tel["contact"] = c[0]
                    if self._env and self._env["kind"] == "soft":
                        tel["sink_deg"] = c[1]
            self.index = i
            self.last_used = time.monotonic()
            self.scene.update(tel, force=True)
            self._cursor_md.content = self._cursor_text(i)
            return self._state_locked()

    def seek_time(self, t: float) -> dict[str, Any]:
        """Pose the scene at the stored sample nearest to ``t`` (s)."""
        return self.seek_index(self.track.index_at(float(t)))

    def state(self) -> dict[str, Any]:
        """The cursor and the pose the scene's arm handles hold now (read back)."""
        with self._lock:
            return self._state_locked()

    def _state_locked(self) -> dict[str, Any]:
        arms = self.scene.arms
        pose: dict[str, Any] = {}
        for name, arm in arms.items():
            p: dict[str, Any] = dict(zip(arm.joint_names, arm.joint_angles))
            p.update({f"tau_e_{j}": v for j, v in zip(arm.joint_names, arm.tau_e)})
            p["contact"] = arm.contact
            pose[name] = p
        tr = self.track
        return {
            "id": self.id, "run_id": self.run_id, "url": self.url,
            "n": len(tr), "index": self.index, "t": float(tr.t[self.index]),
            "t0": float(tr.t[0]), "t1": float(tr.t[-1]),
            "period_s": _f(float(np.median(np.diff(tr.t)))) if len(tr) > 1 else None,
            "pose": pose,
            "joints": list(self.arm.names),
            "environment": self._env,
            "scene_environment": self.scene.environment,
            "sample": tr.frame(self.index),
        }

    def close(self) -> None:
        """Stop the session's scene (frees its port)."""
        self.scene.close()


class ReplayManager:
    """The app's replay sessions (see the module docstring).

    Args:
        max_sessions: most sessions open at once (each is a viser server).
        idle_s: a session unused this long is closed.
        max_rows: longest run (samples) a replay loads.
        scene_factory: builds each session's scene (tests may substitute one).
    """

    def __init__(self, *, max_sessions: int = 4, idle_s: float = 900.0,
                 max_rows: int = 2_000_000,
                 scene_factory: Callable[..., Scene] | None = None) -> None:
        self.max_sessions, self.idle_s, self.max_rows = int(max_sessions), float(idle_s), max_rows
        self._factory = scene_factory
        self._lock = threading.Lock()
        self._sessions: dict[str, ReplaySession] = {}
        self._closed = False

    def open(self, db: sqlite_utils.Database, run: Mapping[str, Any],
             owner: str) -> ReplaySession:
        """Load the run's samples and open a session for ``owner``.

        Raises:
            ReplayLimit: too many sessions open, or the run is too long.
            ValueError: the run has no samples.
        """
        self.reap()
        with self._lock:
            if self._closed:
                raise ReplayLimit("the server is shutting down")
            if len(self._sessions) >= self.max_sessions:
                raise ReplayLimit(
                    f"{len(self._sessions)} 3D replays are open (replay_max_sessions = "
                    f"{self.max_sessions}); close one (leave its run page) or wait "
                    f"{self.idle_s:.0f} s for an idle one to close")
        arm = arm_of(run.get("config") or {})
        track = ReplayTrack.from_archive(db, int(run["id"]), max_rows=self.max_rows,
                                         joints=arm.names)
        session = ReplaySession(run, owner, track, scene_factory=self._factory)
        with self._lock:
            if self._closed or len(self._sessions) >= self.max_sessions:
                session.close()
                raise ReplayLimit("too many 3D replays are open; close one first")
            self._sessions[session.id] = session
        log.info("replay %s… of run %s opened by %s", session.id[:6], session.run_id, owner)
        return session

    def get(self, sid: str) -> ReplaySession | None:
        """The open session ``sid`` (marks it used), or None."""
        self.reap()
        with self._lock:
            s = self._sessions.get(sid)
        if s is not None:
            s.last_used = time.monotonic()
        return s

    def close(self, sid: str) -> bool:
        """Close session ``sid``; False if it was not open."""
        with self._lock:
            s = self._sessions.pop(sid, None)
        if s is None:
            return False
        s.close()
        return True

    def reap(self) -> int:
        """Close the sessions idle for more than ``idle_s``; returns how many."""
        now = time.monotonic()
        with self._lock:
            idle = [sid for sid, s in self._sessions.items() if now - s.last_used > self.idle_s]
            gone = [self._sessions.pop(sid) for sid in idle]
        for s in gone:
            s.close()
        return len(gone)

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)

    def close_all(self) -> None:
        """Close every session (app shutdown); later :meth:`open` calls are refused."""
        with self._lock:
            self._closed = True
            gone = list(self._sessions.values())
            self._sessions.clear()
        for s in gone:
            try:
                s.close()
            except Exception:
                log.exception("closing a replay scene failed")
