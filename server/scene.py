"""The Viser 3D scene of the leader and follower arms.

One :class:`Scene` owns one ``viser.ViserServer`` bound to **loopback only**. Viser has
no authentication and loopback is not a trust boundary, so the listener answers 403 to
every HTTP request and WebSocket handshake that does not carry this process's random
access key (:meth:`Scene.relay_headers`, checked before the handshake); only the lab
server's relay under ``/viser/`` (behind the console login, see
:mod:`server.viser_proxy`) has the key. It shows:

* both two-axis arms side by side (base, yaw column, pitch link, end effector),
  labelled, posed from live telemetry at ≤ 60 Hz (:meth:`Scene.update` drops faster
  frames; the control loop never talks to the scene directly);
* reaction torques τ̂_e per joint as coloured rings (size ∝ |τ̂_e|, red = positive,
  blue = negative) and as a label; contact highlights the follower's end effector;
* the follower's environment (hard block or sponge, the sponge visibly compressed by
  the sink depth);
* safety state, key epochs and public-key fingerprints (panel and 3D label);
* a drag gizmo at the leader's end effector — its position goes through inverse
  kinematics (:func:`encbilat.plant.kinematics.inverse`, clamped to the joint range)
  to :meth:`Scene.on_target` callbacks — and an **E-STOP** button
  (:meth:`Scene.on_estop`).

Handles follow viser's style: :meth:`Scene.add_arm` returns an :class:`ArmHandle`
whose ``joint_angles``/``tau_e``/``contact``/``visible`` setters push updates.

Frame names (viser scene tree, all ``T_parent_local``)::

    /arms/<name>                     T_world_base
    /arms/<name>/yaw                 rotation about base z by θ_yaw
    /arms/<name>/yaw/pitch           at the column top, rotation about −y by θ_pitch
    /arms/<name>/yaw/pitch/ee        end effector at (L, 0, 0)

Examples:
    >>> scene = Scene(port=0)                        # doctest: +SKIP
    >>> scene.on_target(lambda yaw, pitch: print(yaw, pitch))   # doctest: +SKIP
    >>> scene.update({"theta_l_yaw": 0.2, "theta_f_yaw": 0.19})  # doctest: +SKIP
    >>> scene.close()                                # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import hmac
import http
import ipaddress
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import viser
import viser.transforms as vtf

from encbilat.errors import ConfigError
from encbilat.plant.kinematics import ArmGeometry, clamp_joints, forward, inverse

__all__ = [
    "ENV_KINDS",
    "SCENE_KEY_HEADER",
    "TELEMETRY_KEYS",
    "ArmHandle",
    "Scene",
    "default_T_world_base",
]

_log = logging.getLogger(__name__)

EnvKind = Literal["free", "hard", "soft"]
ENV_KINDS: tuple[str, ...] = ("free", "hard", "soft")

TELEMETRY_KEYS: tuple[str, ...] = (
    "theta_l_yaw",
    "theta_l_pitch",
    "theta_f_yaw",
    "theta_f_pitch",
    "tau_l_yaw",
    "tau_l_pitch",
    "tau_f_yaw",
    "tau_f_pitch",
    "contact",
    "sink_deg",
    "safety",
    "epoch_l",
    "epoch_f",
    "fingerprint_l",
    "fingerprint_f",
)
"""Keys :meth:`Scene.update` understands (angles rad, torques Nm, sink in degrees)."""

SCENE_KEY_HEADER = "X-Encbilat-Scene-Key"
"""Header carrying the scene's per-process access key (only the in-process relay has it)."""

# Colours (RGB 0..255).
_GREY = (160, 160, 170)
_DARK = (70, 70, 80)
_LINK_LEADER = (60, 120, 220)
_LINK_FOLLOWER = (230, 140, 40)
_EE_IDLE = (220, 220, 220)
_EE_CONTACT = (255, 30, 30)
_TAU_POS = (230, 50, 50)
_TAU_NEG = (50, 90, 230)
_ALU = (190, 195, 205)
_SPONGE = (240, 215, 70)
_SPONGE_CONTACT = (255, 150, 40)

_RING_BASE_SCALE = 0.03
"""Ring radius (m) at τ̂_e = 0."""
_RING_M_PER_NM = 0.25
"""Ring growth (m per Nm of |τ̂_e|)."""
_RING_MAX = 0.2


def _wxyz_about(axis: Literal["x", "y", "z"], angle: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation by ``angle`` rad about a base axis."""
    c, s = math.cos(0.5 * angle), math.sin(0.5 * angle)
    if axis == "x":
        return (c, s, 0.0, 0.0)
    if axis == "y":
        return (c, 0.0, s, 0.0)
    return (c, 0.0, 0.0, s)


def default_T_world_base(side: Literal["leader", "follower"]) -> npt.NDArray[np.float64]:
    """The default 4×4 base pose: leader at y = +0.35 m, follower at y = −0.35 m.

    Both arms face +x (yaw 0 points along world +x).

    Examples:
        >>> default_T_world_base("leader")[:3, 3].tolist()
        [0.0, 0.35, 0.0]
    """
    if side not in ("leader", "follower"):
        raise ConfigError(f"side must be 'leader' or 'follower'; got {side!r}")
    T = np.eye(4)
    T[1, 3] = 0.35 if side == "leader" else -0.35
    return T


def _check_T(T_world_base: npt.ArrayLike) -> npt.NDArray[np.float64]:
    T = np.asarray(T_world_base, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ConfigError(
            f"T_world_base must be a finite 4x4 homogeneous matrix; got shape {T.shape}"
        )
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
        raise ConfigError(
            "T_world_base[:3, :3] must be a rotation matrix (orthonormal, det +1); "
            "build it e.g. with viser.transforms.SE3(...).as_matrix()"
        )
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ConfigError(f"T_world_base's last row must be [0, 0, 0, 1]; got {T[3].tolist()}")
    return T


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


_GATE_LOCK = threading.Lock()


@contextlib.contextmanager
def _gated_viser_serve(key: bytes, used: list[bool]) -> Iterator[None]:
    """While a ``ViserServer`` is built, wrap websockets' ``serve`` so that viser's
    listener checks :data:`SCENE_KEY_HEADER` in websockets' documented
    ``process_request`` hook, i.e. *before* the WebSocket handshake and before any
    HTTP file is served.

    Why this way: viser (pinned, unmodified) has no auth option and calls
    ``websockets.asyncio.server.serve(..., process_request=<its file server>)`` from its
    server thread; ``ViserServer.__init__`` returns only after that call has bound the
    port, so the window is exactly the constructor. The original ``process_request``
    still runs for requests that pass. ``used`` records that the wrapper ran, so the
    caller can fail closed if a future viser stops going through it.
    """
    import websockets.asyncio.server as ws_server

    original = ws_server.serve

    def serve(handler: Any, *args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        inner = process_request

        def gate(connection: Any, request: Any) -> Any:
            presented = request.headers.get(SCENE_KEY_HEADER, "")
            if not hmac.compare_digest(presented.encode("utf-8", "replace"), key):
                # Same answer for a missing and a wrong key; nothing of the scene leaves.
                return connection.respond(http.HTTPStatus.FORBIDDEN, "Forbidden\n")
            return None if inner is None else inner(connection, request)

        used.append(True)
        return original(handler, *args, process_request=gate, **kwargs)

    with _GATE_LOCK:
        ws_server.serve = serve  # type: ignore[assignment,misc]
        try:
            yield
        finally:
            ws_server.serve = original  # type: ignore[misc]


class ArmHandle:
    """Handle of one arm in the scene (created by :meth:`Scene.add_arm`).

    Setting a property pushes the change to every connected viewer.

    Attributes:
        name: scene name (``/arms/<name>``).
        label: text shown above the arm.
        T_world_base: 4×4 base pose in the world frame (read-only copy).
        geometry: arm dimensions.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        name: str,
        T_world_base: npt.NDArray[np.float64],
        label: str,
        geometry: ArmGeometry,
        link_color: tuple[int, int, int],
    ) -> None:
        self.name = name
        self.label = label
        self.geometry = geometry
        self._T = T_world_base.copy()
        self._joint_angles = (0.0, geometry.pitch_range[0])
        self._tau_e = (0.0, 0.0)
        self._contact = False
        self._visible = True
        self._angles_sent = self._tau_sent = False
        self._ring_sent: list[tuple[float, bool] | None] = [None, None]
        g = geometry
        h, L = g.column_height, g.link_length
        root = f"/arms/{name}"
        self.root_name = root
        self.yaw_name = f"{root}/yaw"
        self.pitch_name = f"{root}/yaw/pitch"
        self.ee_name = f"{root}/yaw/pitch/ee"
        wxyz = vtf.SO3.from_matrix(T_world_base[:3, :3]).wxyz
        s = server.scene
        self._root = s.add_frame(root, show_axes=False, wxyz=wxyz, position=T_world_base[:3, 3])
        s.add_cylinder(
            f"{root}/base", radius=0.06, height=0.02, color=_DARK, position=(0.0, 0.0, 0.01)
        )
        self._yaw = s.add_frame(self.yaw_name, show_axes=False)
        s.add_cylinder(
            f"{self.yaw_name}/column",
            radius=0.02,
            height=h,
            color=_GREY,
            position=(0.0, 0.0, 0.5 * h),
        )
        self._pitch = s.add_frame(self.pitch_name, show_axes=False, position=(0.0, 0.0, h))
        # Link along the pitch frame's +x: a z-aligned cylinder turned by +90° about y.
        s.add_cylinder(
            f"{self.pitch_name}/link",
            radius=0.012,
            height=L,
            color=link_color,
            wxyz=_wxyz_about("y", 0.5 * math.pi),
            position=(0.5 * L, 0.0, 0.0),
        )
        self._ee = s.add_icosphere(
            self.ee_name, radius=0.022, color=_EE_IDLE, position=(L, 0.0, 0.0)
        )
        # Torque rings: yaw ring around the base z axis (fixed to the base), pitch ring
        # around the pitch axis (y of the yaw frame, at the column top).
        self._ring_yaw = s.add_cylinder(
            f"{root}/tau_yaw_ring",
            radius=1.0,
            height=1.0,
            color=_TAU_POS,
            opacity=0.55,
            scale=(_RING_BASE_SCALE, _RING_BASE_SCALE, 0.006),
            position=(0.0, 0.0, 0.03),
        )
        self._ring_pitch = s.add_cylinder(
            f"{self.yaw_name}/tau_pitch_ring",
            radius=1.0,
            height=1.0,
            color=_TAU_POS,
            opacity=0.55,
            scale=(_RING_BASE_SCALE, _RING_BASE_SCALE, 0.006),
            wxyz=_wxyz_about("x", 0.5 * math.pi),
            position=(0.0, 0.0, h),
        )
        self._name_label = s.add_label(
            f"{root}/label", label, position=(0.0, 0.0, h + L + 0.08), anchor="bottom-center"
        )
        self._tau_label = s.add_label(
            f"{root}/tau_label",
            self._tau_text(),
            position=(0.0, -0.08, 0.0),
            anchor="top-center",
            font_screen_scale=0.8,
        )
        self._apply_angles()
        self._apply_tau()

    # -- properties -----------------------------------------------------------------
    @property
    def T_world_base(self) -> npt.NDArray[np.float64]:
        """4×4 base pose in the world frame (a copy)."""
        return self._T.copy()

    @property
    def joint_angles(self) -> tuple[float, float]:
        """(yaw, pitch) in rad as last set; setting it re-poses the arm's frames."""
        return self._joint_angles

    @joint_angles.setter
    def joint_angles(self, value: tuple[float, float]) -> None:
        yaw, pitch = (float(v) for v in value)
        if not (math.isfinite(yaw) and math.isfinite(pitch)):
            raise ConfigError(f"joint_angles must be finite (yaw, pitch) in rad; got {value!r}")
        if (yaw, pitch) == self._joint_angles and self._angles_sent:
            return  # unchanged: no message (the browser re-renders on every one)
        self._joint_angles = (yaw, pitch)
        self._apply_angles()

    @property
    def tau_e(self) -> tuple[float, float]:
        """(yaw, pitch) reaction-torque estimates τ̂_e in Nm; sets rings and label."""
        return self._tau_e

    @tau_e.setter
    def tau_e(self, value: tuple[float, float]) -> None:
        ty, tp = (float(v) for v in value)
        if not (math.isfinite(ty) and math.isfinite(tp)):
            raise ConfigError(f"tau_e must be finite (yaw, pitch) in Nm; got {value!r}")
        if (ty, tp) == self._tau_e and self._tau_sent:
            return
        self._tau_e = (ty, tp)
        self._apply_tau()

    @property
    def contact(self) -> bool:
        """Whether the arm is in contact (end effector highlighted in red)."""
        return self._contact

    @contact.setter
    def contact(self, value: bool) -> None:
        if bool(value) == self._contact:
            return
        self._contact = bool(value)
        self._ee.color = _EE_CONTACT if self._contact else _EE_IDLE

    @property
    def visible(self) -> bool:
        """Whether the whole arm is shown."""
        return self._visible

    @visible.setter
    def visible(self, value: bool) -> None:
        self._visible = bool(value)
        self._root.visible = self._visible

    def end_effector_world(self) -> npt.NDArray[np.float64]:
        """End-effector position (m, world frame) at the current joint angles."""
        p = forward(*self._joint_angles, geometry=self.geometry)
        return self._T[:3, :3] @ p + self._T[:3, 3]

    def world_to_base(self, xyz_world: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Transform a world point (m) into this arm's base frame."""
        p = np.asarray(xyz_world, dtype=np.float64)
        return self._T[:3, :3].T @ (p - self._T[:3, 3])

    # -- internals ------------------------------------------------------------------
    def _apply_angles(self) -> None:
        yaw, pitch = self._joint_angles
        self._yaw.wxyz = _wxyz_about("z", yaw)
        # Pitch raises the +x link from horizontal: rotation about −y.
        self._pitch.wxyz = _wxyz_about("y", -pitch)
        self._angles_sent = True

    def _tau_text(self) -> str:
        ty, tp = self._tau_e
        return f"τ̂e yaw {ty:+.3f} Nm\nτ̂e pitch {tp:+.3f} Nm"

    def _apply_tau(self) -> None:
        # Only what changed is sent: every message costs the viewer's main thread.
        rings = ((self._ring_yaw, self._tau_e[0]), (self._ring_pitch, self._tau_e[1]))
        for j, (ring, tau) in enumerate(rings):
            r = min(_RING_BASE_SCALE + _RING_M_PER_NM * abs(tau), _RING_MAX)
            last = self._ring_sent[j]
            if last is None or last[0] != r:
                ring.scale = (r, r, 0.006)
            if last is None or last[1] != (tau >= 0.0):
                ring.color = _TAU_POS if tau >= 0.0 else _TAU_NEG
            self._ring_sent[j] = (r, tau >= 0.0)
        text = self._tau_text()
        if text != self._tau_label.text or not self._tau_sent:
            self._tau_label.text = text
        self._tau_sent = True


class Scene:
    """The Viser scene of both arms (see the module docstring).

    Args:
        host: bind address; must be a loopback address (Viser has no auth).
        port: TCP port; 0 picks a free one (read it back from :attr:`port`).
        label: title of the viewer's control panel.
        max_rate_hz: :meth:`update` pushes at most this often; faster calls only
            update the cached state.
        geometry: arm dimensions and joint range (both arms).
        default_arms: add the ``leader`` (with the drag gizmo) and ``follower`` arms.
        verbose: let viser print its connection log.
        controls: build the E-STOP button and the leader's drag gizmo. False for a
            scene that commands nothing (an archived run's replay, see
            :mod:`server.scene_replay`): no safety control is shown at all there.

    Raises:
        ConfigError: non-loopback ``host``, bad port or rate.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        label: str = "encbilat",
        max_rate_hz: float = 60.0,
        geometry: ArmGeometry | None = None,
        default_arms: bool = True,
        verbose: bool = False,
        controls: bool = True,
    ) -> None:
        if not _is_loopback(host):
            raise ConfigError(
                f"Scene host must be a loopback address (127.0.0.1, ::1 or localhost); got "
                f"{host!r}. Viser has no authentication: reach it through the lab server's "
                "/viser/ relay instead of exposing it."
            )
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ConfigError(f"port must be an int in 0..65535; got {port!r}")
        if not (math.isfinite(max_rate_hz) and max_rate_hz > 0.0):
            raise ConfigError(f"max_rate_hz must be > 0; got {max_rate_hz!r}")
        self.geometry = geometry if geometry is not None else ArmGeometry()
        self._min_interval = 1.0 / float(max_rate_hz)
        self._controls = bool(controls)
        self._feed_period = 1.0 / 30.0
        self._lock = threading.RLock()
        self._last_push = -math.inf
        self._closed = False
        self._target_cbs: list[Callable[[float, float], None]] = []
        self._estop_cbs: list[Callable[[], None]] = []
        self._arms: dict[str, ArmHandle] = {}
        self._state: dict[str, Any] = {
            "contact": False,
            "sink_deg": 0.0,
            "safety": "IDLE",
            "epoch_l": None,
            "epoch_f": None,
            "fingerprint_l": None,
            "fingerprint_f": None,
        }
        self._env_kind: str = "free"
        self._env_angle = 0.0
        self._env_sink_deg = 0.0
        self._env_sent: tuple[Any, ...] | None = None
        self._feed_stop = threading.Event()
        self._feed_thread: threading.Thread | None = None
        self.last_target: tuple[float, float] | None = None
        """Last (yaw, pitch) in rad sent to :meth:`on_target` callbacks."""

        # Per-process key the relay presents; any other local client gets 403 (loopback
        # is not a trust boundary: every local user can reach 127.0.0.1 ports).
        self._access_key = secrets.token_urlsafe(32)
        used: list[bool] = []
        with _gated_viser_serve(self._access_key.encode("ascii"), used):
            self._server = viser.ViserServer(host=host, port=port, label=label, verbose=verbose)
        if not used:
            self._server.stop()
            raise ConfigError(
                "the installed viser did not start its listener through "
                "websockets.asyncio.server.serve, so the scene's access check cannot be "
                "installed; refusing to expose an unauthenticated scene (pin viser==1.1.1)"
            )
        self._server.scene.set_up_direction("+z")
        # Frame both arms (viser's default camera at (3, 3, 3) shows them tiny).
        self._server.initial_camera.position = (0.9, 0.12, 0.5)
        self._server.initial_camera.look_at = (0.0, 0.12, 0.12)
        self._server.scene.add_grid("/floor", width=2.0, height=2.0, cell_size=0.1)
        self._build_gui()
        self._build_environment()
        self._gizmo: Any = None
        self._gizmo_arm: ArmHandle | None = None
        if default_arms:
            self.add_arm("leader", default_T_world_base("leader"), "Leader",
                         target_gizmo=self._controls)
            self.add_arm("follower", default_T_world_base("follower"), "Follower")
            self._place_environment()

    # -- lifecycle ------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The TCP port viser actually bound (loopback)."""
        return int(self._server.get_port())

    def relay_headers(self) -> dict[str, str]:
        """Headers the in-process relay must send to reach viser (HTTP and WebSocket).

        The key lives only in this process's memory: never log or return it.
        """
        return {SCENE_KEY_HEADER: self._access_key}

    @property
    def server(self) -> viser.ViserServer:
        """The underlying ``viser.ViserServer`` (for extra scene objects)."""
        return self._server

    @property
    def arms(self) -> dict[str, ArmHandle]:
        """Arms by name (a copy of the mapping)."""
        return dict(self._arms)

    @property
    def environment(self) -> dict[str, Any]:
        """What the scene shows of the follower's world: ``kind`` (free, hard, soft),
        ``angle_rad`` of the contact face, the sponge's ``sink_deg`` and ``contact``."""
        with self._lock:
            return {"kind": self._env_kind, "angle_rad": self._env_angle,
                    "sink_deg": self._env_sink_deg, "contact": bool(self._state.get("contact"))}

    def close(self) -> None:
        """Stop the feed thread (if any) and viser, and free the port. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._feed_stop.set()
        if self._feed_thread is not None:
            self._feed_thread.join(timeout=5.0)
        self._server.stop()

    def start_feed(
        self,
        source: Callable[[], Mapping[str, Any] | None],
        rate_hz: float = 30.0,
    ) -> None:
        """Poll ``source()`` at ``rate_hz`` in a daemon thread and :meth:`update` with it.

        ``source`` returns a telemetry dict (keys of :data:`TELEMETRY_KEYS`) or None
        (nothing new). Exceptions from ``source`` are logged and the feed goes on.
        Stopped by :meth:`close`.

        Raises:
            ConfigError: ``rate_hz`` outside (0, 60], or a feed is already running.
        """
        if not (math.isfinite(rate_hz) and 0.0 < rate_hz <= 60.0):
            raise ConfigError(f"rate_hz must be in (0, 60] Hz; got {rate_hz!r}")
        if self._feed_thread is not None:
            raise ConfigError("a telemetry feed is already running; call it once per Scene")
        self._feed_period = 1.0 / rate_hz

        def loop() -> None:
            # the period is read every round: :attr:`feed_rate_hz` may change it (back-off)
            while not self._feed_stop.wait(self._feed_period):
                try:
                    tel = source()
                    if tel:
                        self.update(tel, force=True)
                except Exception:
                    _log.exception("scene telemetry feed: source or update failed")

        self._feed_thread = threading.Thread(target=loop, name="encbilat-scene-feed", daemon=True)
        self._feed_thread.start()

    @property
    def feed_rate_hz(self) -> float:
        """The telemetry feed's current rate (Hz); setting it takes effect next round.

        The lab server lowers it while a viewer lags behind (see
        :class:`server.scene_rate.SceneRate`) and raises it back when it catches up.
        """
        return 1.0 / self._feed_period

    @feed_rate_hz.setter
    def feed_rate_hz(self, value: float) -> None:
        hz = float(value)
        if not (math.isfinite(hz) and 0.0 < hz <= 60.0):
            raise ConfigError(f"feed_rate_hz must be in (0, 60] Hz; got {value!r}")
        self._feed_period = 1.0 / hz

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- construction ---------------------------------------------------------------
    def add_arm(
        self,
        name: str,
        T_world_base: npt.ArrayLike,
        label: str,
        *,
        target_gizmo: bool = False,
    ) -> ArmHandle:
        """Add a two-axis arm.

        Args:
            name: unique scene name (``"leader"``/``"follower"`` are fed by :meth:`update`).
            T_world_base: 4×4 homogeneous base pose in the world frame (z up).
            label: text shown above the arm.
            target_gizmo: attach the drag gizmo for :meth:`on_target` to this arm's end
                effector (at most one arm; a later call moves it).

        Returns:
            The arm's handle.

        Raises:
            ConfigError: duplicate or malformed name, or a bad ``T_world_base``.
        """
        if not name or not name.replace("_", "").isalnum():
            raise ConfigError(f"arm name must be a non-empty identifier; got {name!r}")
        with self._lock:
            if name in self._arms:
                raise ConfigError(f"an arm named {name!r} already exists; choose another name")
            T = _check_T(T_world_base)
            color = _LINK_FOLLOWER if name == "follower" else _LINK_LEADER
            arm = ArmHandle(self._server, name, T, label, self.geometry, color)
            self._arms[name] = arm
            if target_gizmo:
                self._attach_gizmo(arm)
            return arm

    def _attach_gizmo(self, arm: ArmHandle) -> None:
        if self._gizmo is not None:
            self._gizmo.remove()
        self._gizmo_arm = arm
        gizmo = self._server.scene.add_transform_controls(
            "/target",
            scale=0.12,
            disable_rotations=True,
            depth_test=False,
            position=arm.end_effector_world(),
        )

        async def _on_update(event: viser.TransformControlsEvent) -> None:
            if event.phase in ("update", "end"):  # "start" carries the old pose
                self._handle_drag(np.asarray(event.target.position), event.phase)

        gizmo.on_update(_on_update)
        self._gizmo = gizmo

    def _build_gui(self) -> None:
        gui = self._server.gui
        self._estop: Any = None
        if self._controls:
            self._estop = gui.add_button("E-STOP", color="red",
                                         hint="Stop the running trial now")

            async def _on_click(_: viser.GuiEvent) -> None:
                self._fire_estop()

            self._estop.on_click(_on_click)
        self._status_md = gui.add_markdown(self._status_markdown())
        self._status_label = self._server.scene.add_label(
            "/status", self._status_text(), position=(0.0, 0.0, 0.75), anchor="bottom-center"
        )

    def _build_environment(self) -> None:
        s = self._server.scene
        self._env_frame = s.add_frame("/env", show_axes=False)
        self._env_rot = s.add_frame("/env/rot", show_axes=False)
        self._hard = s.add_box(
            "/env/rot/hard_block", color=_ALU, dimensions=(1.0, 1.0, 1.0), visible=False
        )
        self._sponge = s.add_box(
            "/env/rot/sponge", color=_SPONGE, dimensions=(1.0, 1.0, 1.0), visible=False
        )

    # -- callbacks --------------------------------------------------------------------
    def on_target(self, callback: Callable[[float, float], None]) -> Callable[[float, float], None]:
        """Register ``callback(yaw_rad, pitch_rad)`` fired on every gizmo drag update.

        The angles come from inverse kinematics of the dragged point in the leader's
        base frame, clamped to the joint range (yaw ±120°, pitch 10–80°). Callbacks
        run on viser's event loop: they must not block (put into a queue).

        Returns:
            ``callback`` (usable as a decorator).
        """
        self._target_cbs.append(callback)
        return callback

    def on_estop(self, callback: Callable[[], None]) -> Callable[[], None]:
        """Register ``callback()`` fired when the E-STOP button is clicked.

        Runs on viser's event loop: it must not block.

        Returns:
            ``callback`` (usable as a decorator).
        """
        self._estop_cbs.append(callback)
        return callback

    def _handle_drag(self, position_world: npt.NDArray[np.float64], phase: str) -> None:
        arm = self._gizmo_arm
        if arm is None:
            return
        yaw, pitch = inverse(arm.world_to_base(position_world), geometry=self.geometry)
        yaw, pitch = clamp_joints(yaw, pitch, geometry=self.geometry)
        self.last_target = (yaw, pitch)
        for cb in list(self._target_cbs):
            try:
                cb(yaw, pitch)
            except Exception:  # a faulty consumer must not kill viser's loop
                _log.exception("scene target callback failed")
        if phase == "end" and self._gizmo is not None:
            # Snap the gizmo onto the reachable point the target actually is.
            p = forward(yaw, pitch, geometry=self.geometry)
            self._gizmo.position = arm._T[:3, :3] @ p + arm._T[:3, 3]

    def _fire_estop(self) -> None:
        _log.warning("E-STOP pressed in the 3D scene")
        for cb in list(self._estop_cbs):
            try:
                cb()
            except Exception:
                _log.exception("scene E-STOP callback failed")

    # -- environment / status -------------------------------------------------------------
    def set_environment(
        self, kind: EnvKind, block_angle_rad: float = 0.0, sink_deg: float = 0.0
    ) -> None:
        """Show the follower's environment.

        The contact face of the block lies in the vertical plane through the follower's
        yaw axis at yaw = ``block_angle_rad``; the material is on the side of larger yaw
        (a follower yawing past ``block_angle_rad`` pushes into it).

        Args:
            kind: ``"free"`` (nothing), ``"hard"`` (aluminium block) or ``"soft"`` (sponge).
            block_angle_rad: yaw of the contact face in the follower's base frame, rad.
            sink_deg: how far the sponge is pressed in (degrees of yaw, ≥ 0); the sponge's
                front face moves back by that angle. Ignored for the hard block.

        Raises:
            ConfigError: unknown ``kind`` or non-finite/negative values.
        """
        if kind not in ENV_KINDS:
            raise ConfigError(f"kind must be one of {ENV_KINDS}; got {kind!r}")
        a, s = float(block_angle_rad), float(sink_deg)
        if not math.isfinite(a):
            raise ConfigError(f"block_angle_rad must be finite; got {block_angle_rad!r}")
        if not (math.isfinite(s) and s >= 0.0):
            raise ConfigError(f"sink_deg must be finite and >= 0; got {sink_deg!r}")
        with self._lock:
            self._env_kind, self._env_angle, self._env_sink_deg = kind, a, s
            self._state["sink_deg"] = s
            self._place_environment()
            self._env_sent = (kind, a, s, bool(self._state.get("contact")))

    def _place_environment(self) -> None:
        follower = self._arms.get("follower")
        if follower is not None:
            T = follower._T
            self._env_frame.wxyz = vtf.SO3.from_matrix(T[:3, :3]).wxyz
            self._env_frame.position = T[:3, 3]
        self._env_rot.wxyz = _wxyz_about("z", self._env_angle)
        g = self.geometry
        L, h = g.link_length, g.column_height
        x0, x1 = 0.35 * L, 1.15 * L  # radial extent of the block
        r_mid = 0.5 * (x0 + x1)
        z_dims = (h - 0.05, h + L * math.sin(g.pitch_range[1]) + 0.02)
        zc, dz = 0.5 * (z_dims[0] + z_dims[1]), z_dims[1] - z_dims[0]
        thick = 0.08
        self._hard.scale = (x1 - x0, thick, dz)
        self._hard.position = (r_mid, 0.5 * thick, zc)
        # Sponge: back face fixed at y = thick; the front face sinks by r·sink.
        front = min(r_mid * math.radians(self._env_sink_deg), 0.95 * thick)
        self._sponge.scale = (x1 - x0, thick - front, dz)
        self._sponge.position = (r_mid, 0.5 * (front + thick), zc)
        self._hard.visible = self._env_kind == "hard"
        self._sponge.visible = self._env_kind == "soft"
        contact = bool(self._state.get("contact"))
        self._sponge.color = _SPONGE_CONTACT if contact else _SPONGE
        self._hard.color = (235, 120, 120) if contact else _ALU

    def set_status(
        self,
        safety_state: str,
        epochs: Mapping[str, int | None] | None = None,
        fingerprints: Mapping[str, str | None] | None = None,
    ) -> None:
        """Show the safety state and each side's key epoch / public-key fingerprint.

        Args:
            safety_state: e.g. ``"RUNNING"``, ``"SAFE_HOLD"``, ``"ESTOP"``.
            epochs: ``{"leader": 3, "follower": 3}`` (missing keys keep previous).
            fingerprints: ``{"leader": "ab12…", "follower": "…"}`` — public-key
                fingerprints only, never secrets.
        """
        with self._lock:
            self._state["safety"] = str(safety_state)
            for side, key in (("leader", "l"), ("follower", "f")):
                if epochs and side in epochs:
                    self._state[f"epoch_{key}"] = epochs[side]
                if fingerprints and side in fingerprints:
                    self._state[f"fingerprint_{key}"] = fingerprints[side]
            self._apply_status()

    def _status_text(self) -> str:
        st = self._state
        return (
            f"safety: {st['safety']}   contact: {'YES' if st['contact'] else 'no'}\n"
            f"key epoch L {self._ep(st['epoch_l'])} / F {self._ep(st['epoch_f'])}"
        )

    @staticmethod
    def _fp(fp: object) -> str:
        return "—" if fp is None else str(fp)[:16]

    @staticmethod
    def _ep(epoch: object) -> str:
        return "—" if epoch is None else str(epoch)

    def _status_markdown(self) -> str:
        st = self._state
        safety = str(st["safety"])
        bad = safety.upper() not in ("IDLE", "RUNNING", "READY", "OK", "DONE", "REPLAY")
        badge = f"**⚠ {safety}**" if bad else f"**{safety}**"
        return (
            f"**Safety:** {badge}  \n"
            f"**Contact:** {'yes' if st['contact'] else 'no'}  \n"
            f"**Leader key:** epoch {self._ep(st['epoch_l'])}, "
            f"`{self._fp(st['fingerprint_l'])}`  \n"
            f"**Follower key:** epoch {self._ep(st['epoch_f'])}, "
            f"`{self._fp(st['fingerprint_f'])}`"
        )

    def _apply_status(self) -> None:
        md, text = self._status_markdown(), self._status_text()
        if md != self._status_md.content:
            self._status_md.content = md
        if text != self._status_label.text:
            self._status_label.text = text

    # -- telemetry ----------------------------------------------------------------------
    def update(self, telemetry: Mapping[str, Any], *, force: bool = False) -> bool:
        """Apply one telemetry frame (keys in :data:`TELEMETRY_KEYS`; missing keep previous).

        Call at 30–60 Hz from the supervisor, never at the control rate. Frames closer
        than ``1/max_rate_hz`` to the last pushed one only update the cached state and
        are not sent (the next pushed frame carries the latest values).

        Args:
            telemetry: angles in rad, torques in Nm, ``sink_deg`` in degrees,
                ``contact`` bool, ``safety`` str, epochs int, fingerprints str.
            force: push even if the rate limit would drop the frame.

        Returns:
            True if the frame was pushed to the viewers, False if rate-limited.

        Raises:
            ConfigError: a numeric field is not a finite number.
        """
        vals: dict[str, Any] = {}
        for k in (
            "theta_l_yaw",
            "theta_l_pitch",
            "theta_f_yaw",
            "theta_f_pitch",
            "tau_l_yaw",
            "tau_l_pitch",
            "tau_f_yaw",
            "tau_f_pitch",
            "sink_deg",
        ):
            if k in telemetry and telemetry[k] is not None:
                v = float(telemetry[k])
                if not math.isfinite(v):
                    raise ConfigError(f"telemetry[{k!r}] must be finite; got {telemetry[k]!r}")
                vals[k] = v
        for k in ("contact",):
            if k in telemetry and telemetry[k] is not None:
                vals[k] = bool(telemetry[k])
        for k in ("safety", "epoch_l", "epoch_f", "fingerprint_l", "fingerprint_f"):
            if k in telemetry and telemetry[k] is not None:
                vals[k] = telemetry[k]
        with self._lock:
            self._state.update(vals)
            now = time.monotonic()
            if not force and now - self._last_push < self._min_interval:
                return False
            if self._closed:
                return False
            self._last_push = now
            self._push()
            return True

    def _push(self) -> None:
        st = self._state
        with self._server.atomic():
            for name, key in (("leader", "l"), ("follower", "f")):
                arm = self._arms.get(name)
                if arm is None:
                    continue
                yaw0, pitch0 = arm.joint_angles
                arm.joint_angles = (
                    st.get(f"theta_{key}_yaw", yaw0),
                    st.get(f"theta_{key}_pitch", pitch0),
                )
                t0 = arm.tau_e
                arm.tau_e = (st.get(f"tau_{key}_yaw", t0[0]), st.get(f"tau_{key}_pitch", t0[1]))
                if name == "follower":
                    arm.contact = bool(st["contact"])
            if self._env_kind == "soft" and st["sink_deg"] != self._env_sink_deg:
                self._env_sink_deg = max(0.0, float(st["sink_deg"]))
            env_key = (self._env_kind, self._env_angle, self._env_sink_deg, bool(st["contact"]))
            if env_key != self._env_sent:
                self._place_environment()
                self._env_sent = env_key
            self._apply_status()
