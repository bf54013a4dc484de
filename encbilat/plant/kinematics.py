"""Forward and inverse kinematics of the two-axis (yaw, pitch) arm.

The arm of the seed paper has a vertical yaw column and one pitch link. In the base
frame ``T_world_base`` (z up):

* the yaw joint rotates about the base z axis (θ₁ = yaw, 0 along +x, positive
  counter-clockwise seen from above);
* the pitch joint sits on top of a column of height ``h`` and raises a link of
  length ``L`` from the horizontal (θ₂ = pitch, measured from horizontal, positive up).

The end effector is therefore

.. math::

    p(\\theta_1, \\theta_2) = \\begin{bmatrix}
        L \\cos\\theta_2 \\cos\\theta_1 \\\\
        L \\cos\\theta_2 \\sin\\theta_1 \\\\
        h + L \\sin\\theta_2
    \\end{bmatrix}

and the reachable set is a patch of the sphere of radius ``L`` around the shoulder
``(0, 0, h)``. :func:`inverse` returns the joint angles of the reachable point closest
to a target (clamped to the joint range, yaw ±120°, pitch 10–80°, DESIGN §3).

Any arm given as data (:class:`~encbilat.plant.arm.ArmParams`, each joint with its
:class:`~encbilat.plant.arm.JointKinematics`) has the generic :func:`chain_forward`
(every joint's frame and the tool tip) and the numeric :func:`chain_inverse` (damped
least squares, clamped to each joint's range); for the seed arm they agree with the
analytic :func:`forward` / :func:`inverse` above.

Pure numpy; no web imports.

Examples:
    >>> import numpy as np
    >>> from encbilat.plant.kinematics import forward, inverse
    >>> p = forward(0.3, np.deg2rad(45.0))
    >>> yaw, pitch = inverse(p)
    >>> bool(np.isclose(yaw, 0.3) and np.isclose(pitch, np.deg2rad(45.0)))
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from encbilat.errors import ConfigError
from encbilat.plant.arm import ArmParams, JointKinematics

__all__ = [
    "COLUMN_HEIGHT_M",
    "LINK_LENGTH_M",
    "PITCH_RANGE_RAD",
    "YAW_RANGE_RAD",
    "ArmGeometry",
    "ChainPose",
    "chain_forward",
    "chain_inverse",
    "clamp_joints",
    "forward",
    "inverse",
    "joint_rotation",
]

COLUMN_HEIGHT_M = 0.15
"""Default height of the yaw column (base to pitch axis) in m."""
LINK_LENGTH_M = 0.3
"""Default length of the pitch link (pitch axis to end effector) in m."""
YAW_RANGE_RAD = (math.radians(-120.0), math.radians(120.0))
"""Yaw joint range (min, max) in rad (DESIGN §3: ±120°)."""
PITCH_RANGE_RAD = (math.radians(10.0), math.radians(80.0))
"""Pitch joint range (min, max) in rad, from horizontal (DESIGN §3: 10–80°)."""


@dataclass(frozen=True, slots=True)
class ArmGeometry:
    """Dimensions and joint range of the two-axis arm.

    Attributes:
        column_height: base → pitch axis, in m.
        link_length: pitch axis → end effector, in m.
        yaw_range: (min, max) yaw in rad.
        pitch_range: (min, max) pitch in rad, measured from horizontal.

    Examples:
        >>> ArmGeometry().link_length
        0.3
    """

    column_height: float = COLUMN_HEIGHT_M
    link_length: float = LINK_LENGTH_M
    yaw_range: tuple[float, float] = YAW_RANGE_RAD
    pitch_range: tuple[float, float] = PITCH_RANGE_RAD

    def __post_init__(self) -> None:
        if not (math.isfinite(self.column_height) and self.column_height >= 0.0):
            raise ConfigError(
                f"column_height must be a finite length >= 0 m; got {self.column_height!r}"
            )
        if not (math.isfinite(self.link_length) and self.link_length > 0.0):
            raise ConfigError(
                f"link_length must be a finite length > 0 m; got {self.link_length!r}"
            )
        for name, (lo, hi) in (("yaw_range", self.yaw_range), ("pitch_range", self.pitch_range)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ConfigError(
                    f"{name} must be finite (min, max) with min <= max in rad; got {(lo, hi)!r}"
                )


_DEFAULT = ArmGeometry()


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{name} must be a finite angle in rad; got {value!r}")
    return v


def clamp_joints(yaw: float, pitch: float, geometry: ArmGeometry = _DEFAULT) -> tuple[float, float]:
    """Clamp (yaw, pitch) in rad into the joint range of ``geometry``.

    Examples:
        >>> clamp_joints(3.0, 0.0) == (ArmGeometry().yaw_range[1], ArmGeometry().pitch_range[0])
        True
    """
    y = _finite("yaw", yaw)
    p = _finite("pitch", pitch)
    ylo, yhi = geometry.yaw_range
    plo, phi = geometry.pitch_range
    return min(max(y, ylo), yhi), min(max(p, plo), phi)


def forward(yaw: float, pitch: float, geometry: ArmGeometry = _DEFAULT) -> npt.NDArray[np.float64]:
    """End-effector position (m) in the base frame for joint angles (rad).

    Angles are used as given (not clamped), so the function is also valid for
    visualizing out-of-range telemetry.

    Args:
        yaw: θ₁ about the base z axis, rad.
        pitch: θ₂ from horizontal, rad.
        geometry: arm dimensions.

    Returns:
        ``(3,)`` array ``[x, y, z]`` in m.

    Raises:
        ConfigError: an angle is not finite.

    Examples:
        >>> forward(0.0, 0.0).round(6).tolist()
        [0.3, 0.0, 0.15]
    """
    y = _finite("yaw", yaw)
    p = _finite("pitch", pitch)
    L = geometry.link_length
    return np.array(
        [
            L * math.cos(p) * math.cos(y),
            L * math.cos(p) * math.sin(y),
            geometry.column_height + L * math.sin(p),
        ],
        dtype=np.float64,
    )


def inverse(xyz: npt.ArrayLike, geometry: ArmGeometry = _DEFAULT) -> tuple[float, float]:
    """Joint angles (rad) of the reachable end-effector point closest to ``xyz``.

    The yaw is the azimuth of the target clamped to the yaw range; the pitch is the
    elevation of the target, seen from the shoulder, in the vertical plane of that
    yaw, clamped to the pitch range. For a target inside the yaw range this is the
    exact closest point of the reachable sphere patch; a target on the vertical axis
    (no azimuth) keeps yaw 0.

    Args:
        xyz: target position ``[x, y, z]`` in m, base frame.
        geometry: arm dimensions and joint range.

    Returns:
        ``(yaw, pitch)`` in rad, inside the joint range.

    Raises:
        ConfigError: ``xyz`` is not three finite numbers.

    Examples:
        >>> import numpy as np
        >>> yaw, pitch = inverse([0.0, 1.0, 0.15 + 1.0])   # 45° up, 90° left
        >>> round(float(np.rad2deg(yaw)), 6), round(float(np.rad2deg(pitch)), 6)
        (90.0, 45.0)
    """
    p = np.asarray(xyz, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ConfigError(
            f"xyz must be three finite coordinates [x, y, z] in m; got {xyz!r} (shape {p.shape})"
        )
    x, y, z = (float(v) for v in p)
    horiz = math.hypot(x, y)
    yaw = math.atan2(y, x) if horiz > 1e-12 else 0.0
    ylo, yhi = geometry.yaw_range
    yaw = min(max(yaw, ylo), yhi)
    # Component of the target along the link's horizontal direction at that yaw.
    u = x * math.cos(yaw) + y * math.sin(yaw)
    w = z - geometry.column_height
    pitch = math.atan2(w, u) if (abs(u) > 1e-12 or abs(w) > 1e-12) else 0.0
    plo, phi = geometry.pitch_range
    pitch = min(max(pitch, plo), phi)
    return yaw, pitch


# -- chains of joints given as data ---------------------------------------------------


def joint_rotation(kin: JointKinematics, theta: float) -> npt.NDArray[np.float64]:
    """The 3×3 rotation of a joint at angle ``theta`` (rad) in its parent's frame.

    Examples:
        >>> from encbilat.plant.arm import JointKinematics
        >>> joint_rotation(JointKinematics("pitch"), math.pi / 2) @ [1.0, 0.0, 0.0]
        array([6.123234e-17, 0.000000e+00, 1.000000e+00])
    """
    a = kin.sign * float(theta)
    c, s = math.cos(a), math.sin(a)
    if kin.axis == "z":
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    # about −y: +x turns toward +z for positive angles (raises the link)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def _axis_vector(kin: JointKinematics) -> npt.NDArray[np.float64]:
    # the rotation axis (times the sign) in the joint's own frame
    v = np.array([0.0, 0.0, 1.0]) if kin.axis == "z" else np.array([0.0, -1.0, 0.0])
    return kin.sign * v


@dataclass(frozen=True, slots=True)
class ChainPose:
    """The pose of an arm at some joint angles (all in the arm's base frame, m).

    Attributes:
        frames: each joint's 4×4 frame ``T_base_joint`` (after its rotation), in order.
        tip: the tool tip ``[x, y, z]``.
    """

    frames: tuple[npt.NDArray[np.float64], ...]
    tip: npt.NDArray[np.float64]

    @property
    def origins(self) -> npt.NDArray[np.float64]:
        """``(N, 3)`` joint origins."""
        return np.array([T[:3, 3] for T in self.frames])


def _thetas(arm: ArmParams, thetas: npt.ArrayLike, name: str = "thetas"
            ) -> npt.NDArray[np.float64]:
    try:
        th = np.asarray(thetas, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected {len(arm)} angles in rad, got {thetas!r}") from None
    if th.shape[0] != len(arm) or not np.all(np.isfinite(th)):
        raise ConfigError(
            f"{name}: expected {len(arm)} finite angles in rad (joints {list(arm.names)}), "
            f"got {np.asarray(thetas).tolist()!r}"
        )
    return th


def chain_forward(arm: ArmParams, thetas: npt.ArrayLike) -> ChainPose:
    """Every joint frame and the tool tip of ``arm`` at joint angles ``thetas`` (rad).

    Angles are used as given (not clamped): valid for out-of-range telemetry too.

    Raises:
        ConfigError: not one finite angle per joint.

    Examples:
        >>> from encbilat.plant.arm import DEFAULT_ARM
        >>> chain_forward(DEFAULT_ARM, [0.0, 0.0]).tip.round(6).tolist()
        [0.3, 0.0, 0.15]
    """
    th = _thetas(arm, thetas)
    T = np.eye(4)
    frames = []
    for kin, q in zip(arm.kinematics, th.tolist()):
        local = np.eye(4)
        local[:3, :3] = joint_rotation(kin, q)
        local[:3, 3] = kin.origin
        T = T @ local
        frames.append(T)
    tip = T[:3, :3] @ np.asarray(arm.tool) + T[:3, 3]
    return ChainPose(tuple(frames), tip)


def _jacobian(arm: ArmParams, pose: ChainPose) -> npt.NDArray[np.float64]:
    cols = []
    for kin, T in zip(arm.kinematics, pose.frames):
        w = T[:3, :3] @ _axis_vector(kin)  # the axis is the same before and after turning
        cols.append(np.cross(w, pose.tip - T[:3, 3]))
    return np.array(cols).T


def chain_inverse(arm: ArmParams, xyz: npt.ArrayLike, thetas0: npt.ArrayLike | None = None,
                  *, damping: float = 1e-3, max_iter: int = 500, tol: float = 1e-13
                  ) -> npt.NDArray[np.float64]:
    """Joint angles (rad) that bring the tool tip of ``arm`` closest to ``xyz``.

    Damped least squares from ``thetas0`` (default: each joint's ``theta0``), clamped to
    each joint's range at every step; a joint held at a bound by the target drops out of
    the step, so the others still move. When the first joint turns about z at the base
    (a yaw), it starts at the target's azimuth (clamped), which is its exact answer for
    a seed-like arm and keeps the search out of the wrong half-turn.

    Args:
        arm: the arm (joints with kinematics and limits, tool tip).
        xyz: target ``[x, y, z]`` in the base frame, m.
        thetas0: start angles (e.g. the current pose), one per joint.
        damping: λ of the damped least squares, m.
        max_iter: most steps.
        tol: stop when the gradient of the squared distance (over the joints not held
            at a bound) is below this (m²/rad).

    Returns:
        ``(N,)`` angles inside the joint ranges.

    Raises:
        ConfigError: ``xyz`` not three finite numbers, or bad ``thetas0``.

    Examples:
        >>> from encbilat.plant.arm import DEFAULT_ARM
        >>> p = forward(0.3, 0.8)
        >>> np.round(chain_inverse(DEFAULT_ARM, p), 9).tolist()
        [0.3, 0.8]
    """
    p = np.asarray(xyz, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ConfigError(
            f"xyz must be three finite coordinates [x, y, z] in m; got {xyz!r} (shape {p.shape})"
        )
    lo = np.array([j.physics.theta_min for j in arm.joints])
    hi = np.array([j.physics.theta_max for j in arm.joints])
    th = (np.array([j.physics.theta0 for j in arm.joints]) if thetas0 is None
          else _thetas(arm, thetas0, "thetas0"))  # fmt: skip
    th = np.clip(th, lo, hi)
    k0 = arm.kinematics[0]
    if k0.axis == "z" and not np.any(k0.origin[:2]) and math.hypot(p[0], p[1]) > 1e-12:
        th[0] = min(max(k0.sign * math.atan2(p[1], p[0]), lo[0]), hi[0])
    lam2 = float(damping) ** 2
    n = len(arm)
    pose = chain_forward(arm, th)
    err = float(np.sum((p - pose.tip) ** 2))

    def trial(alpha: float, step: npt.NDArray[np.float64]
              ) -> tuple[float, npt.NDArray[np.float64], ChainPose]:
        new = np.clip(th + alpha * step, lo, hi)
        new_pose = chain_forward(arm, new)
        return float(np.sum((p - new_pose.tip) ** 2)), new, new_pose

    for _ in range(int(max_iter)):
        e = p - pose.tip
        J = _jacobian(arm, pose)
        free = np.ones(n, dtype=bool)
        step = np.zeros(n)
        for _pass in range(n):
            Jf = J[:, free]
            step = np.zeros(n)
            step[free] = np.linalg.solve(Jf.T @ Jf + lam2 * np.eye(int(free.sum())), Jf.T @ e)
            # a joint at a bound that the step pushes further out is held there
            out = free & (((th <= lo) & (step < 0.0)) | ((th >= hi) & (step > 0.0)))
            if not out.any():
                break
            free &= ~out
        grad = J[:, free].T @ e
        if not free.any() or float(np.max(np.abs(grad))) <= tol:
            break  # stationary (the closest reachable point), or every joint at a bound
        # Line search along the damped Gauss–Newton step: for a target out of reach
        # the full step overshoots (the distance curves more than JᵀJ says), so the
        # minimum of a parabola through f(0), f'(0), f(1) is tried as well.
        f1, th1, pose1 = trial(1.0, step)
        slope = -2.0 * float(grad @ step[free])
        curv = f1 - err - slope
        best = (f1, th1, pose1)
        if curv > 0.0:
            alpha = -slope / (2.0 * curv)
            if 0.0 < alpha < 1.0:
                cand = trial(alpha, step)
                if cand[0] < best[0]:
                    best = cand
        alpha = 0.5
        while best[0] >= err and alpha > 1e-6:
            best = trial(alpha, step)
            alpha *= 0.5
        if best[0] >= err:
            break  # no step lowers the distance any more
        err, th, pose = best
    return th
