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
from dataclasses import asdict, fields
from typing import Any

from encbilat.control.params import ControllerParams
from encbilat.errors import ConfigError
from encbilat.plant.arm import (
    DEFAULT_ARM,
    SEED_LINK_M,
    SEED_PITCH_JOINT,
    SEED_YAW_JOINT,
    ArmParams,
    Joint,
    JointKinematics,
    JointMotion,
    JointPhysics,
)
from encbilat.plant.nonlinear import GravityFrictionModel, model_from_dict

__all__ = ["ARMS", "ELBOW_JOINT", "ELBOW_KINEMATICS", "FOREARM_M", "THREE_JOINT_ARM",
           "arm_from_dict", "arm_names", "arm_to_dict", "get_arm", "resolve_arm"]

#: The elbow's true terms: a lighter link hanging below the horizontal (gravity
#: 0.03·sin(θ − 90°), i.e. −0.03 cos θ Nm, pulling it toward 90°) and friction.
TRUE_F_ELBOW = GravityFrictionModel(
    a_g=0.03, b_g=1.0, c_g=-math.pi / 2, a_f=0.004, b_f=50.0, c_f=0.0, d_f=0.008, e_f=0.0
)

#: The forearm (elbow axis → tool tip), m.
FOREARM_M = 0.25

#: The elbow sits at the end of the upper arm (the seed's 0.3 m pitch link) and turns
#: about the upper arm's +y: its angle is the forearm's bend **below** the upper arm's
#: direction (``axis="pitch", sign=-1``): 0 = straight along the upper arm, 90° = at a
#: right angle below it (where its gravity term pulls it); its range is 20–110°.
ELBOW_KINEMATICS = JointKinematics("pitch", sign=-1.0, origin=(SEED_LINK_M, 0.0, 0.0))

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
    kinematics=ELBOW_KINEMATICS,
)  # fmt: skip

#: yaw, shoulder pitch (the seed's pitch joint, renamed) and elbow pitch.
THREE_JOINT_ARM = ArmParams(
    (SEED_YAW_JOINT, Joint("shoulder", SEED_PITCH_JOINT.physics, SEED_PITCH_JOINT.controller,
                           SEED_PITCH_JOINT.f_hat, SEED_PITCH_JOINT.motion,
                           SEED_PITCH_JOINT.kinematics), ELBOW_JOINT),
    name="three-joint", tool=(FOREARM_M, 0.0, 0.0),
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


def arm_to_dict(arm: ArmParams) -> dict[str, Any]:
    """A JSON-able form of an arm (inverse of :func:`arm_from_dict`), e.g. for a node
    config's ``"arm"``."""
    joints = []
    for j in arm.joints:
        phys = {f.name: getattr(j.physics, f.name) for f in fields(j.physics)}
        phys["f"] = j.physics.f.to_dict()
        joints.append({"name": j.name, "physics": phys, "controller": j.controller.to_dict(),
                       "f_hat": None if j.f_hat is None else j.f_hat.to_dict(),
                       "motion": asdict(j.motion),
                       "kinematics": None if j.kinematics is None else j.kinematics.to_dict()})
    return {"name": arm.name, "joints": joints, "encoder_counts": arm.encoder_counts,
            "substeps_min": arm.substeps_min, "max_substep_s": arm.max_substep_s,
            "tool": list(arm.tool)}


def _preset_kinematics(name: str) -> JointKinematics | None:
    # Dicts written before joints had kinematics: a preset joint of that name keeps its
    # geometry; any other joint gets the default by its place (None).
    for arm in ARMS.values():
        for j in arm.joints:
            if j.name == name and j.kinematics is not None:
                return j.kinematics
    return None


def arm_from_dict(data: Any) -> ArmParams:
    """An arm from :func:`arm_to_dict`'s form (validated; errors name the field).

    A dict without ``kinematics`` (written before joints had them) still loads: a joint
    named like a preset's keeps that geometry, others get :func:`default_kinematics
    <encbilat.plant.arm.default_kinematics>`; without ``tool`` the tool tip is the end
    of the seed's link (the three-joint preset's forearm for an arm named like it).

    Raises:
        ConfigError: a missing or invalid field.
    """
    if not isinstance(data, dict) or not isinstance(data.get("joints"), list):
        raise ConfigError("arm: expected a preset name or an object with a 'joints' list")
    joints = []
    for n, jd in enumerate(data["joints"]):
        where = f"arm.joints[{n}]"
        if not isinstance(jd, dict):
            raise ConfigError(f"{where}: expected an object")
        try:
            phys = dict(jd["physics"])
            phys["f"] = model_from_dict(dict(phys["f"]))
            fh = jd.get("f_hat")
            if "kinematics" in jd:
                kd = jd["kinematics"]
                kin = None if kd is None else JointKinematics.from_dict(kd)
            else:
                kin = _preset_kinematics(str(jd["name"]))
            joints.append(Joint(
                str(jd["name"]), JointPhysics(**phys),
                ControllerParams.from_dict(dict(jd["controller"])),
                None if fh is None else model_from_dict(dict(fh)),
                JointMotion(**dict(jd.get("motion") or {})), kin,
            ))  # fmt: skip
        except KeyError as exc:
            raise ConfigError(f"{where}: missing field {exc}") from None
        except ConfigError as exc:
            raise ConfigError(f"{where}.{exc}" if str(exc).startswith("kinematics")
                              else f"{where}: {exc}") from None  # fmt: skip
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
    extra = {k: data[k] for k in ("encoder_counts", "substeps_min", "max_substep_s", "tool")
             if k in data}  # fmt: skip
    name = str(data.get("name", "custom"))
    if "tool" not in data and name in ARMS:
        extra["tool"] = ARMS[name].tool
    try:
        return ArmParams(tuple(joints), name=name, **extra)
    except TypeError as exc:
        raise ConfigError(f"arm: {exc}") from None


def resolve_arm(arm: Any) -> ArmParams:
    """An arm from a preset name, an :func:`arm_to_dict` object or an ``ArmParams``."""
    if isinstance(arm, ArmParams):
        return arm
    if isinstance(arm, str):
        return get_arm(arm)
    return arm_from_dict(arm)
