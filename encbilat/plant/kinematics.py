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

__all__ = [
    "COLUMN_HEIGHT_M",
    "LINK_LENGTH_M",
    "PITCH_RANGE_RAD",
    "YAW_RANGE_RAD",
    "ArmGeometry",
    "clamp_joints",
    "forward",
    "inverse",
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
