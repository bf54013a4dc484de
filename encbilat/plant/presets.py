"""Arm presets: arms defined as data (an :class:`~encbilat.plant.arm.ArmParams` is an
ordered tuple of :class:`~encbilat.plant.arm.Joint`).

- ``"seed"`` — the seed's two-joint arm (yaw, pitch): :data:`~encbilat.plant.arm.DEFAULT_ARM`;
- ``"three-joint"`` — yaw, shoulder pitch with gravity (the seed's pitch joint) and an
  elbow pitch with gravity: :data:`THREE_JOINT_ARM`.

To add an arm, define its joints and register it (or pass the ``ArmParams`` to
``run_trial(..., arm=...)`` directly):

Example:
    >>> import math
    >>> from encbilat.control.params import ControllerParams
    >>> from encbilat.plant.arm import DEFAULT_ARM, Joint, JointPhysics
    >>> from encbilat.plant.nonlinear import ZERO_F
    >>> wrist = Joint("wrist", JointPhysics(inertia=2e-4, torque_constant=0.3,
    ...               f=ZERO_F, current_max=2.0, theta_min=-1.0, theta_max=1.0),
    ...               ControllerParams(J_nom=2e-5, K_nom=0.3, K_p=120.0, K_d=80.0))
    >>> DEFAULT_ARM.with_joint(wrist).names
    ('yaw', 'pitch', 'wrist')
    >>> get_arm("three-joint").names
    ('yaw', 'shoulder', 'elbow')
"""

from __future__ import annotations

import math

from encbilat.control.params import ControllerParams
from encbilat.errors import ConfigError
from encbilat.plant.arm import (
    DEFAULT_ARM,
    SEED_PITCH_JOINT,
    SEED_YAW_JOINT,
    ArmParams,
    Joint,
    JointMotion,
    JointPhysics,
)
from encbilat.plant.nonlinear import GravityFrictionModel

__all__ = ["ARMS", "ELBOW_JOINT", "THREE_JOINT_ARM", "arm_names", "get_arm"]

#: The elbow's true terms: a lighter link hanging below the horizontal (gravity
#: 0.03·sin(θ − 90°), i.e. −0.03 cos θ Nm, pulling it toward 90°) and friction.
TRUE_F_ELBOW = GravityFrictionModel(
    a_g=0.03, b_g=1.0, c_g=-math.pi / 2, a_f=0.004, b_f=50.0, c_f=0.0, d_f=0.008, e_f=0.0
)

#: An elbow pitch joint: reflected inertia ≈ 10× the controller's nominal one, as on the
#: seed's joints, so the same gains keep the loop stable at the seed's periods.
ELBOW_JOINT = Joint(
    "elbow",
    JointPhysics(
        inertia=2.5e-4, torque_constant=0.32 * 1.02, f=TRUE_F_ELBOW, current_max=3.0,
        theta_min=math.radians(20.0), theta_max=math.radians(110.0),
        theta0=math.radians(60.0), tau_max=2.0,
    ),
    ControllerParams(J_nom=2.5e-5, K_nom=0.32, K_p=120.0, K_d=80.0),
    f_hat=TRUE_F_ELBOW,
    motion=JointMotion(center_deg=60.0, amplitude_deg=15.0, freq_hz=0.3,
                       hand_stiffness=0.02, hand_damping=0.004),
)  # fmt: skip

#: yaw, shoulder pitch (the seed's pitch joint, renamed) and elbow pitch.
THREE_JOINT_ARM = ArmParams(
    (SEED_YAW_JOINT, Joint("shoulder", SEED_PITCH_JOINT.physics, SEED_PITCH_JOINT.controller,
                           SEED_PITCH_JOINT.f_hat, SEED_PITCH_JOINT.motion), ELBOW_JOINT),
    name="three-joint",
)  # fmt: skip

#: Preset name → arm.
ARMS: dict[str, ArmParams] = {"seed": DEFAULT_ARM, "three-joint": THREE_JOINT_ARM}


def arm_names() -> list[str]:
    """The registered preset names."""
    return list(ARMS)


def get_arm(name: str) -> ArmParams:
    """The preset arm named ``name``.

    Raises:
        ConfigError: no such preset (the message lists them).
    """
    try:
        return ARMS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"arm: expected one of {arm_names()}, got {name!r}") from None
