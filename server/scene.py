"""The Viser 3D scene of the leader and follower arms.

One :class:`Scene` owns one ``viser.ViserServer`` bound to **loopback only**. Viser has
no authentication and loopback is not a trust boundary, so the listener answers 403 to
every HTTP request and WebSocket handshake that does not carry this process's random
access key (:meth:`Scene.relay_headers`, checked before the handshake); only the lab
server's relay under ``/viser/`` (behind the console login, see
:mod:`server.viser_proxy`) has the key. It shows:

* both arms side by side, built from the arm's joint list (base, one frame, link and
  torque ring per joint, end effector at the tool tip; :meth:`Scene.set_arm` rebuilds
  them for another arm), labelled, posed from live telemetry at ≤ 60 Hz
  (:meth:`Scene.update` drops faster
  frames; the control loop never talks to the scene directly);
* reaction torques τ̂_e per joint as coloured rings (size ∝ |τ̂_e|, red = positive,
  blue = negative) and as a label; contact highlights the follower's end effector;
* the follower's environment (hard block or sponge, the sponge visibly compressed by
  the sink depth);
* safety state, key epochs and public-key fingerprints (panel and 3D label);
* a drag gizmo at the leader's end effector — its position goes through inverse
  kinematics (:func:`encbilat.plant.kinematics.chain_inverse`, clamped to each joint's
  range) to :meth:`Scene.on_target` callbacks — and an **E-STOP** button
  (:meth:`Scene.on_estop`).

Handles follow viser's style: :meth:`Scene.add_arm` returns an :class:`ArmHandle`
whose ``joint_angles``/``tau_e``/``contact``/``visible`` setters push updates.

Frame names (viser scene tree, all ``T_parent_local``), one frame per joint at its
:class:`~encbilat.plant.arm.JointKinematics` origin; for the seed arm::

    /arms/<name>                     T_world_base
    /arms/<name>/yaw                 rotation about base z by θ_yaw
    /arms/<name>/yaw/pitch           at the column top, rotation about −y by θ_pitch
    /arms/<name>/yaw/pitch/ee        end effector at the tool tip (L, 0, 0)

and for the three-joint preset ``/arms/<name>/yaw/shoulder/elbow/ee``.

Examples:
    >>> scene = Scene(port=0)                        # doctest: +SKIP
    >>> scene.on_target(lambda *thetas: print(thetas))   # doctest: +SKIP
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
from encbilat.plant.arm import DEFAULT_ARM, ArmParams, JointKinematics
from encbilat.plant.kinematics import chain_forward, chain_inverse

__all__ = [
    "ENV_KINDS",
    "SCENE_KEY_HEADER",
    "TELEMETRY_KEYS",
    "ArmHandle",
    "Scene",
    "arm_extent",
    "default_T_world_base",
    "joint_keys",
    "telemetry_keys",
]

_log = logging.getLogger(__name__)

EnvKind = Literal["free", "hard", "soft"]
ENV_KINDS: tuple[str, ...] = ("free", "hard", "soft")

_STATUS_KEYS = ("contact", "sink_deg", "safety", "epoch_l", "epoch_f", "fingerprint_l",
                "fingerprint_f")  # fmt: skip


def joint_keys(joints: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The per-joint telemetry keys of an arm's joints: ``theta_l_<j>``, ``theta_f_<j>``,
    ``tau_l_<j>``, ``tau_f_<j>`` (angles rad, τ̂e Nm).

    Example:
        >>> joint_keys(("yaw",))
        ('theta_l_yaw', 'theta_f_yaw', 'tau_l_yaw', 'tau_f_yaw')
    """
    return tuple(f"{q}_{s}_{j}" for q in ("theta", "tau") for j in joints for s in ("l", "f"))


def telemetry_keys(joints: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Keys :meth:`Scene.update` understands for an arm with these joints."""
    return (*joint_keys(joints), *_STATUS_KEYS)


TELEMETRY_KEYS: tuple[str, ...] = telemetry_keys(DEFAULT_ARM.names)
"""Keys :meth:`Scene.update` understands for the seed arm (angles rad, torques Nm, sink
in degrees); an arm's are :func:`telemetry_keys` of its joint names."""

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


def _wxyz_of(kin: JointKinematics, theta: float) -> tuple[float, float, float, float]:
    """The quaternion of a joint at ``theta`` in its parent's frame (see
    :func:`encbilat.plant.kinematics.joint_rotation`)."""
    if kin.axis == "z":
        return _wxyz_about("z", kin.sign * theta)
    return _wxyz_about("y", -kin.sign * theta)  # "pitch" turns about −y


def _wxyz_z_to(d: npt.NDArray[np.float64]) -> tuple[float, float, float, float]:
    """The quaternion turning +z onto the direction ``d`` (a cylinder's axis)."""
    n = float(np.linalg.norm(d))
    if n < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    u = d / n
    c = float(u[2])
    if c > 1.0 - 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    if c < -1.0 + 1e-12:
        return (0.0, 1.0, 0.0, 0.0)
    axis = np.cross([0.0, 0.0, 1.0], u)
    axis /= np.linalg.norm(axis)
    half = 0.5 * math.acos(c)
    w, sn = math.cos(half), math.sin(half)
    return (w, float(axis[0] * sn), float(axis[1] * sn), float(axis[2] * sn))


def arm_extent(arm: ArmParams) -> tuple[float, float]:
    """(base → second joint height, length of the chain after it), in m: for the seed
    the column (0.15 m) and the link (0.3 m); the scene places labels and blocks by it."""
    kins = arm.kinematics
    h = float(kins[1].origin[2]) if len(kins) > 1 else 0.0
    reach = sum(float(np.linalg.norm(k.origin)) for k in kins[2:])
    return h, reach + float(np.linalg.norm(arm.tool))


class ArmHandle:
    """Handle of one arm in the scene (created by :meth:`Scene.add_arm`).

    Built from the arm's joint list: one nested frame per joint (``/arms/<name>/<j1>/
    <j2>/…``, each at its :class:`~encbilat.plant.arm.JointKinematics` origin), one
    link per joint (to the next joint's origin or the tool tip), the end effector
    ``…/ee`` at the tool tip and one torque ring per joint (in the parent's frame, about
    the joint's axis, ``tau_<joint>_ring``). Setting a property pushes the change to
    every connected viewer.

    Attributes:
        name: scene name (``/arms/<name>``).
        label: text shown above the arm.
        T_world_base: 4×4 base pose in the world frame (read-only copy).
        arm: the arm drawn (joints, kinematics, tool tip).
        joint_names: the joint names, in order.
        frame_names: scene names of the joint frames, in order.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        name: str,
        T_world_base: npt.NDArray[np.float64],
        label: str,
        arm: ArmParams,
        link_color: tuple[int, int, int],
    ) -> None:
        self.name = name
        self.label = label
        self.arm = arm
        self.joint_names: tuple[str, ...] = arm.names
        n = len(arm)
        self._kins = arm.kinematics
        self._T = T_world_base.copy()
        self._joint_angles: tuple[float, ...] = tuple(
            min(max(0.0, j.physics.theta_min), j.physics.theta_max) for j in arm.joints)
        self._tau_e: tuple[float, ...] = (0.0,) * n
        self._contact = False
        self._visible = True
        self._angles_sent = self._tau_sent = False
        self._ring_sent: list[tuple[float, bool] | None] = [None] * n
        root = f"/arms/{name}"
        self.root_name = root
        wxyz = vtf.SO3.from_matrix(T_world_base[:3, :3]).wxyz
        s = server.scene
        self._nodes: list[Any] = []
        self._root = s.add_frame(root, show_axes=False, wxyz=wxyz, position=T_world_base[:3, 3])
        self._nodes.append(s.add_cylinder(
            f"{root}/base", radius=0.06, height=0.02, color=_DARK, position=(0.0, 0.0, 0.01)
        ))
        self._frames: list[Any] = []
        self._rings: list[Any] = []
        self.frame_names: list[str] = []
        parent = root
        for k, (jname, kin) in enumerate(zip(self.joint_names, self._kins)):
            path = f"{parent}/{jname}"
            # the joint's torque ring sits in the parent frame, around the joint's axis
            ring_pos = np.asarray(kin.origin) + (np.array([0.0, 0.0, 0.03]) if kin.axis == "z"
                                                 else 0.0)  # fmt: skip
            self._rings.append(s.add_cylinder(
                f"{parent}/tau_{jname}_ring", radius=1.0, height=1.0, color=_TAU_POS,
                opacity=0.55, scale=(_RING_BASE_SCALE, _RING_BASE_SCALE, 0.006),
                wxyz=(1.0, 0.0, 0.0, 0.0) if kin.axis == "z" else _wxyz_about("x", 0.5 * math.pi),
                position=tuple(float(v) for v in ring_pos),
            ))  # fmt: skip
            frame = s.add_frame(path, show_axes=False, position=kin.origin)
            self._frames.append(frame)
            self.frame_names.append(path)
            # the link: from this joint to the next one's origin (or the tool tip)
            d = np.asarray(self._kins[k + 1].origin if k + 1 < n else arm.tool)
            length = float(np.linalg.norm(d))
            if length > 1e-9:
                column = kin.axis == "z"
                self._nodes.append(s.add_cylinder(
                    f"{path}/link", radius=0.02 if column else 0.012, height=length,
                    color=_GREY if column else link_color, wxyz=_wxyz_z_to(d),
                    position=tuple(float(v) for v in 0.5 * d),
                ))  # fmt: skip
            parent = path
        self.ee_name = f"{parent}/ee"
        self._ee = s.add_icosphere(self.ee_name, radius=0.022, color=_EE_IDLE,
                                   position=arm.tool)  # fmt: skip
        h, length = arm_extent(arm)
        self._name_label = s.add_label(
            f"{root}/label", label, position=(0.0, 0.0, h + length + 0.08),
            anchor="bottom-center",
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
    def joint_angles(self) -> tuple[float, ...]:
        """The joint angles in rad (joint order) as last set; setting them re-poses the
        arm's frames."""
        return self._joint_angles

    @joint_angles.setter
    def joint_angles(self, value: tuple[float, ...]) -> None:
        angles = self._vector(value, "joint_angles", "rad")
        if angles == self._joint_angles and self._angles_sent:
            return  # unchanged: no message (the browser re-renders on every one)
        self._joint_angles = angles
        self._apply_angles()

    @property
    def tau_e(self) -> tuple[float, ...]:
        """Reaction-torque estimates τ̂_e in Nm (joint order); sets rings and label."""
        return self._tau_e

    @tau_e.setter
    def tau_e(self, value: tuple[float, ...]) -> None:
        taus = self._vector(value, "tau_e", "Nm")
        if taus == self._tau_e and self._tau_sent:
            return
        self._tau_e = taus
        self._apply_tau()

    def _vector(self, value: Any, what: str, unit: str) -> tuple[float, ...]:
        try:
            out = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            out = ()
        if len(out) != len(self.joint_names) or not all(math.isfinite(v) for v in out):
            raise ConfigError(f"{what} must be {len(self.joint_names)} finite values in {unit} "
                              f"({', '.join(self.joint_names)}); got {value!r}")  # fmt: skip
        return out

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
        p = chain_forward(self.arm, self._joint_angles).tip
        return self._T[:3, :3] @ p + self._T[:3, 3]

    def world_to_base(self, xyz_world: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Transform a world point (m) into this arm's base frame."""
        p = np.asarray(xyz_world, dtype=np.float64)
        return self._T[:3, :3].T @ (p - self._T[:3, 3])

    def remove(self) -> None:
        """Take the arm out of the scene (every node it added)."""
        for node in [self._name_label, self._tau_label, self._ee, *self._nodes, *self._rings,
                     *reversed(self._frames), self._root]:  # fmt: skip
            with contextlib.suppress(Exception):
                node.remove()

    # -- internals ------------------------------------------------------------------
    def _apply_angles(self) -> None:
        for frame, kin, theta in zip(self._frames, self._kins, self._joint_angles):
            frame.wxyz = _wxyz_of(kin, theta)
        self._angles_sent = True

    def _tau_text(self) -> str:
        return "\n".join(f"τ̂e {j} {t:+.3f} Nm" for j, t in zip(self.joint_names, self._tau_e))

    def _apply_tau(self) -> None:
        # Only what changed is sent: every message costs the viewer's main thread.
        for j, (ring, tau) in enumerate(zip(self._rings, self._tau_e)):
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
        arm: the arm both sides draw (joints, kinematics, limits; default the seed's);
            :meth:`set_arm` rebuilds them for another arm.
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
        arm: ArmParams | None = None,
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
        self.arm: ArmParams = DEFAULT_ARM if arm is None else arm
        if not isinstance(self.arm, ArmParams):
            raise ConfigError(f"arm must be an ArmParams; got {type(self.arm).__name__}")
        self._min_interval = 1.0 / float(max_rate_hz)
        self._controls = bool(controls)
        self._feed_period = 1.0 / 30.0
        self._lock = threading.RLock()
        self._last_push = -math.inf
        self._closed = False
        self._target_cbs: list[Callable[..., None]] = []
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
        self.last_target: tuple[float, ...] | None = None
        """Last joint angles (rad, joint order) sent to :meth:`on_target` callbacks."""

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
            self._add_default_arms()

    def _add_default_arms(self) -> None:
        self.add_arm("leader", default_T_world_base("leader"), "Leader",
                     target_gizmo=self._controls)
        self.add_arm("follower", default_T_world_base("follower"), "Follower")
        self._place_environment()

    def set_arm(self, arm: ArmParams) -> bool:
        """Draw ``arm`` from now on: the arms are rebuilt from its joint list (frames,
        links, rings, labels) at their base poses, the posture starts at rest and the
        telemetry keys become its joints'. A no-op for the arm already shown.

        Returns:
            True if the arms were rebuilt.

        Raises:
            ConfigError: ``arm`` is not an ``ArmParams``.
        """
        if not isinstance(arm, ArmParams):
            raise ConfigError(f"arm must be an ArmParams; got {type(arm).__name__}")
        with self._lock:
            if arm == self.arm:
                return False
            self.arm = arm
            self.last_target = None
            old = dict(self._arms)
            had_gizmo = self._gizmo_arm is not None
            with self._server.atomic():
                if self._gizmo is not None:
                    self._gizmo.remove()
                    self._gizmo, self._gizmo_arm = None, None
                for handle in old.values():
                    handle.remove()
                self._arms.clear()
                # the old arm's joint values must not pose the new one
                for k in [k for k in self._state if k.startswith(("theta_", "tau_"))]:
                    del self._state[k]
                for name, handle in old.items():
                    gizmo = had_gizmo and name == "leader"
                    self.add_arm(name, handle._T, handle.label, target_gizmo=gizmo)
                self._place_environment()
                self._apply_status()
            return True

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
        """Add an arm drawn from :attr:`arm`'s joint list.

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
            arm = ArmHandle(self._server, name, T, label, self.arm, color)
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
    def on_target(self, callback: Callable[..., None]) -> Callable[..., None]:
        """Register ``callback(θ_1, …, θ_N)`` (rad, joint order; for the seed
        ``(yaw, pitch)``) fired on every gizmo drag update.

        The angles come from inverse kinematics of the dragged point in the leader's
        base frame (:func:`~encbilat.plant.kinematics.chain_inverse` from the leader's
        current pose), clamped to each joint's range. Callbacks run on viser's event
        loop: they must not block (put into a queue).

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
        start = self.last_target if self.last_target is not None else arm.joint_angles
        if len(start) != len(arm.arm):
            start = arm.joint_angles
        thetas = tuple(float(v) for v in chain_inverse(
            arm.arm, arm.world_to_base(position_world), start))  # fmt: skip
        self.last_target = thetas
        for cb in list(self._target_cbs):
            try:
                cb(*thetas)
            except Exception:  # a faulty consumer must not kill viser's loop
                _log.exception("scene target callback failed")
        if phase == "end" and self._gizmo is not None:
            # Snap the gizmo onto the reachable point the target actually is.
            p = chain_forward(arm.arm, thetas).tip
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
        h, L = arm_extent(self.arm)
        x0, x1 = 0.35 * L, 1.15 * L  # radial extent of the block
        r_mid = 0.5 * (x0 + x1)
        top = self.arm.joints[1].physics.theta_max if len(self.arm) > 1 else 0.5 * math.pi
        z_dims = (h - 0.05, h + L * math.sin(min(top, 0.5 * math.pi)) + 0.02)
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
            f"key epoch L {self._ep(st['epoch_l'])} / F {self._ep(st['epoch_f'])}\n"
            f"arm {self.arm.name}: {', '.join(self.arm.names)}"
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
            f"`{self._fp(st['fingerprint_f'])}`  \n"
            f"**Arm:** {self.arm.name} ({len(self.arm)} joints: {', '.join(self.arm.names)})"
        )

    def _apply_status(self) -> None:
        md, text = self._status_markdown(), self._status_text()
        if md != self._status_md.content:
            self._status_md.content = md
        if text != self._status_label.text:
            self._status_label.text = text

    # -- telemetry ----------------------------------------------------------------------
    def update(self, telemetry: Mapping[str, Any], *, force: bool = False) -> bool:
        """Apply one telemetry frame (keys of :func:`telemetry_keys` of the arm's joints;
        missing keep previous).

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
        for k in (*joint_keys(self.arm.names), "sink_deg"):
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
                names = arm.joint_names
                th0, t0 = arm.joint_angles, arm.tau_e
                arm.joint_angles = tuple(st.get(f"theta_{key}_{j}", v) for j, v in zip(names, th0))
                arm.tau_e = tuple(st.get(f"tau_{key}_{j}", v) for j, v in zip(names, t0))
                if name == "follower":
                    arm.contact = bool(st["contact"])
            if self._env_kind == "soft" and st["sink_deg"] != self._env_sink_deg:
                self._env_sink_deg = max(0.0, float(st["sink_deg"]))
            env_key = (self._env_kind, self._env_angle, self._env_sink_deg, bool(st["contact"]))
            if env_key != self._env_sent:
                self._place_environment()
                self._env_sent = env_key
            self._apply_status()
