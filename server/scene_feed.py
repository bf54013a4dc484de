"""Glue between the lab server and its Viser scene (:mod:`server.scene`).

* :func:`scene_telemetry` maps a :class:`~server.live.LiveHub` snapshot (the active
  real-time trial's live state, keys like ``theta_l_yaw``, ``tau_f_elbow``,
  ``safety_l``, ``epoch_l``, ``fingerprint_l``) to the scene's telemetry
  (:func:`~server.scene.telemetry_keys` of the run's joints).
* :class:`SceneBridge` owns the scene for the app: it starts it on loopback, feeds it
  from the hub at ``rate_hz``, rebuilds its arms when a run with another arm starts
  (:func:`arm_of` its config), turns the scene's E-STOP into a supervisor e-stop (on
  a thread of its own: viser's event loop must never block) and its drag target into
  the interactive operator's hand target of the running trial.

Examples:
    >>> scene_telemetry({"active": {"theta_l_yaw": 0.1, "safety": "running",
    ...                             "epoch_l": 1}, "safety": "normal"})["safety"]
    'RUNNING'
    >>> scene_telemetry({"active": None, "safety": "estop"})["safety"]
    'ESTOP'
"""

from __future__ import annotations

import logging
import math
import re
import threading
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from encbilat.plant.arm import DEFAULT_ARM, ArmParams
from encbilat.plant.presets import resolve_arm
from encbilat.trial import TrialConfig
from server import crud
from server.scene import Scene
from server.scene_rate import SceneRate

if TYPE_CHECKING:
    from server.live import LiveHub
    from server.scene import Scene
    from server.supervisor import Supervisor

__all__ = ["SceneBridge", "arm_of", "contact_of", "environment_of", "scene_telemetry"]

log = logging.getLogger("encbilat.server.scene")

# per-joint scene keys (theta_l_<joint>, tau_f_<joint>, …): whatever joints the run has
_JOINT_KEY = re.compile(r"^(theta|tau)_[lf]_[a-z][a-z0-9_]*$")
_PASS = ("epoch_l", "epoch_f", "fingerprint_l", "fingerprint_f", "contact")


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def scene_telemetry(snapshot: Mapping[str, Any]) -> dict[str, Any]:
    """Scene telemetry (keys of :data:`~server.scene.TELEMETRY_KEYS`) from a hub snapshot.

    The safety shown is the worst of the server's (``estop`` after an e-stop) and the
    nodes' (``safe_hold``, ``estop``); with no active real-time trial it is ``IDLE``
    (or the server's non-normal state). Non-finite numbers are left out (the scene
    keeps the previous value).
    """
    active = snapshot.get("active") or {}
    if not isinstance(active, Mapping) or active.get("kind") not in (None, "realtime"):
        active = {}
    out: dict[str, Any] = {}
    for key in [k for k in active if _JOINT_KEY.match(str(k))] + ["sink_deg"]:
        v = _finite(active.get(key))
        if v is not None:
            out[key] = v
    for key in _PASS:
        if active.get(key) is not None:
            out[key] = active[key]
    server_safety = str(snapshot.get("safety") or "normal")
    node_safety = str(active.get("safety") or "") if active else ""
    if server_safety == "estop" or node_safety == "estop":
        safety = "ESTOP"
    elif node_safety == "safe_hold" or server_safety == "safe_hold":
        safety = "SAFE_HOLD"
    elif active:
        safety = node_safety.upper() or "RUNNING"
    else:
        safety = "IDLE"
    out["safety"] = safety
    return out


def arm_of(config: Mapping[str, Any]) -> ArmParams:
    """The arm of a run config (its ``arm``: a preset name or an arm dict; the seed's
    when it names none).

    Raises:
        ConfigError: the config's ``arm`` is invalid.

    Example:
        >>> arm_of({"arm": "three-joint"}).names
        ('yaw', 'shoulder', 'elbow')
    """
    arm = config.get("arm")
    return DEFAULT_ARM if arm is None else resolve_arm(arm)


def environment_of(config: Mapping[str, Any]) -> dict[str, Any] | None:
    """The follower's world of a run config: ``{kind, axis, angle_rad, direction}``.

    ``kind`` is the scenario's environment (free, hard, soft), the block sits on ``axis``
    at ``angle_rad``; ``direction`` is +1 when the material lies beyond the angle
    (larger angles), −1 below it (as the trial runner builds the block). ``None`` when
    the scenario cannot be resolved (a backend may know scenarios encbilat does not).

    Example:
        >>> env = environment_of({"scenario": "hard-contact"})
        >>> env["kind"], env["axis"], round(math.degrees(env["angle_rad"]))
        ('hard', 'yaw', 20)
    """
    try:

        kwargs = {k: config[k] for k in ("scenario", "overrides") if config.get(k) is not None}
        sc = TrialConfig(**kwargs, mode="plain").resolved_scenario()
        angle = math.radians(float(sc.block_angle_deg))
        center = math.radians(float(getattr(sc, f"{sc.block_axis}_center_deg")))
    except Exception:
        return None
    return {"kind": str(sc.environment), "axis": str(sc.block_axis), "angle_rad": angle,
            "direction": 1 if angle >= center else -1}


def contact_of(env: Mapping[str, Any] | None, telemetry: Mapping[str, Any]
               ) -> tuple[bool, float] | None:
    """(in contact, penetration in degrees) of the follower from its angle, or None.

    Example:
        >>> env = {"kind": "soft", "axis": "yaw", "angle_rad": 0.2, "direction": 1}
        >>> contact_of(env, {"theta_f_yaw": 0.25})[0], contact_of(env, {"theta_f_yaw": 0.1})
        (True, (False, 0.0))
    """
    if not env or env.get("kind") == "free":
        return None
    theta = _finite(telemetry.get(f"theta_f_{env['axis']}"))
    if theta is None:
        return None
    pen = (theta - float(env["angle_rad"])) * int(env["direction"])
    return pen >= 0.0, max(0.0, math.degrees(pen))


class SceneBridge:
    """The app's scene: started on loopback, fed from the hub, wired to the supervisor.

    Args:
        hub: the live-state hub (source of postures, torques, safety, key epochs).
        supervisor: receives the scene's E-STOP and drag targets.
        port: the scene's loopback port (0 = a free one).
        rate_hz: feed rate (≤ 60 Hz), the ceiling of the back-off.
        min_hz: the back-off's floor (see :class:`server.scene_rate.SceneRate`).
        scene_factory: builds the scene (tests may substitute one).
    """

    def __init__(self, hub: LiveHub, supervisor: Supervisor, *, port: int = 0,
                 rate_hz: float = 30.0, min_hz: float = 2.0,
                 scene_factory: Callable[..., Scene] | None = None) -> None:
        self.hub, self.supervisor = hub, supervisor
        self.port_setting, self.rate_hz = int(port), float(min(rate_hz, 60.0))
        # the relay reports every viewer's lag here; the feed slows while one lags
        self.rate = SceneRate(self.rate_hz, min_hz=min(float(min_hz), self.rate_hz),
                              on_change=self._rate_changed)
        self._factory = scene_factory
        self.scene: Scene | None = None
        self._last_version = -1
        self.targets_sent = 0
        self._env_run: int | None = None
        self._env: dict[str, Any] | None = None

    def start(self) -> Scene:
        """Start the scene and its feed; returns it."""
        if self._factory is None:

            factory: Callable[..., Scene] = Scene
        else:
            factory = self._factory
        scene = factory(host="127.0.0.1", port=self.port_setting, label="encbilat lab")
        scene.on_estop(self._on_estop)
        scene.on_target(self._on_target)
        scene.start_feed(self._source, rate_hz=self.rate_hz)
        self.scene = scene
        return scene

    def _rate_changed(self, hz: float) -> None:
        log.info("scene: push rate now %.1f Hz (a viewer %s)", hz,
                 "lags" if hz < self.rate_hz else "caught up")
        if self.scene is not None:
            self.scene.feed_rate_hz = hz

    @property
    def port(self) -> int:
        """The scene's actual loopback port."""
        if self.scene is None:
            raise RuntimeError("the scene is not started (viser_enabled is off or start-up "
                               "has not run)")
        return self.scene.port

    def relay_headers(self) -> dict[str, str]:
        """The scene's access headers for the in-process relay (never sent to clients)."""
        if self.scene is None:
            raise RuntimeError("the scene is not started")
        return self.scene.relay_headers()

    def close(self) -> None:
        """Stop the feed and the scene."""
        if self.scene is not None:
            self.scene.close()

    def _source(self) -> dict[str, Any] | None:
        version, snap = self.hub.snapshot()
        if version == self._last_version:
            return None
        self._last_version = version
        out = scene_telemetry(snap)
        self._follow_environment(snap)
        if "contact" not in out:
            # the live state has no contact flag: derive it from the follower's angle
            c = contact_of(self._env, out)
            if c is not None:
                out["contact"] = c[0]
                if self._env and self._env["kind"] == "soft":
                    out["sink_deg"] = c[1]
        return out

    def _follow_environment(self, snap: Mapping[str, Any]) -> None:
        """Show the active real-time run's block (kind, angle) when the run changes."""
        active = snap.get("active") or {}
        rid = active.get("run_id") if isinstance(active, Mapping) else None
        if rid == self._env_run:
            return
        self._env_run, self._env = rid, None
        arm: ArmParams | None = None
        if rid is not None:
            try:

                with self.supervisor.storage.reader() as db:
                    run = crud.get_run(db, int(rid))
                config = (run or {}).get("config") or {}
                self._env = environment_of(config)
                arm = arm_of(config)
            except Exception:
                log.exception("scene: the environment of run %s could not be read", rid)
        scene = self.scene
        if scene is None:
            return
        if arm is not None:
            # a run with another arm: the scene's arms are rebuilt from its joint list
            try:
                if scene.set_arm(arm):
                    log.info("scene: showing arm %s (%s)", arm.name, ", ".join(arm.names))
            except Exception:
                log.exception("scene: could not show the arm of run %s", rid)
        env = self._env
        try:
            # the scene draws blocks in the yaw plane; other axes are not drawn as one
            if env and env["kind"] != "free" and env["axis"] == "yaw":
                scene.set_environment(env["kind"], env["angle_rad"])
            else:
                scene.set_environment("free")
        except Exception:
            log.exception("scene: could not show the environment of run %s", rid)

    def _on_estop(self) -> None:
        def run() -> None:

            try:
                out = self.supervisor.estop(actor="scene")
                self.supervisor.storage.submit(lambda db: crud.audit(
                    db, actor="scene", action="safety.estop", detail={**out, "via": "scene"}))
            except Exception:
                log.exception("E-STOP from the 3D scene failed")

        threading.Thread(target=run, name="encbilat-scene-estop", daemon=True).start()

    def _on_target(self, *theta: float) -> None:
        try:
            if self.supervisor.set_target(theta):
                self.targets_sent += 1
        except Exception:
            log.exception("scene drag target could not be forwarded")
