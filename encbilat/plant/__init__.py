"""Plants: simulated two-axis arms, environments, operators, the hardware driver protocol.

See :mod:`encbilat.plant.driver` for the :class:`ArmDriver` contract that a real arm
implements as well.
"""

from encbilat.plant.arm import DEFAULT_ARM as DEFAULT_ARM
from encbilat.plant.arm import ENCODER_COUNTS as ENCODER_COUNTS
from encbilat.plant.arm import ArmParams as ArmParams
from encbilat.plant.arm import Joint as Joint
from encbilat.plant.arm import JointMotion as JointMotion
from encbilat.plant.arm import JointPhysics as JointPhysics
from encbilat.plant.arm import SimulatedArm as SimulatedArm
from encbilat.plant.driver import AXES as AXES
from encbilat.plant.driver import ArmDriver as ArmDriver
from encbilat.plant.driver import ArmLimits as ArmLimits
from encbilat.plant.driver import JointLimits as JointLimits
from encbilat.plant.environment import Block as Block
from encbilat.plant.environment import FreeSpace as FreeSpace
from encbilat.plant.environment import hard_block as hard_block
from encbilat.plant.environment import soft_block as soft_block
from encbilat.plant.nonlinear import SEED_F_PITCH as SEED_F_PITCH
from encbilat.plant.nonlinear import SEED_F_YAW as SEED_F_YAW
from encbilat.plant.nonlinear import TRUE_F_PITCH as TRUE_F_PITCH
from encbilat.plant.nonlinear import TRUE_F_YAW as TRUE_F_YAW
from encbilat.plant.nonlinear import ZERO_F as ZERO_F
from encbilat.plant.nonlinear import CableFrictionModel as CableFrictionModel
from encbilat.plant.nonlinear import FModel as FModel
from encbilat.plant.nonlinear import GravityFrictionModel as GravityFrictionModel
from encbilat.plant.nonlinear import ZeroModel as ZeroModel
from encbilat.plant.nonlinear import model_from_dict as model_from_dict
from encbilat.plant.nonlinear import model_from_json as model_from_json
from encbilat.plant.operator import Chirp as Chirp
from encbilat.plant.operator import Constant as Constant
from encbilat.plant.operator import CsvTrajectory as CsvTrajectory
from encbilat.plant.operator import Hand as Hand
from encbilat.plant.operator import HoldAndPush as HoldAndPush
from encbilat.plant.operator import InteractiveTarget as InteractiveTarget
from encbilat.plant.operator import Sine as Sine
from encbilat.plant.operator import Trajectory as Trajectory
from encbilat.plant.presets import ARMS as ARMS
from encbilat.plant.presets import THREE_JOINT_ARM as THREE_JOINT_ARM
from encbilat.plant.presets import get_arm as get_arm
from encbilat.plant.terms import ExternalTorque as ExternalTorque
from encbilat.plant.terms import SpringTerm as SpringTerm
from encbilat.plant.terms import WallTerm as WallTerm

__all__ = [
    "ARMS",
    "AXES",
    "DEFAULT_ARM",
    "ENCODER_COUNTS",
    "SEED_F_PITCH",
    "SEED_F_YAW",
    "THREE_JOINT_ARM",
    "TRUE_F_PITCH",
    "TRUE_F_YAW",
    "ZERO_F",
    "ArmDriver",
    "ArmLimits",
    "ArmParams",
    "Block",
    "CableFrictionModel",
    "Chirp",
    "Constant",
    "CsvTrajectory",
    "ExternalTorque",
    "FModel",
    "FreeSpace",
    "GravityFrictionModel",
    "Hand",
    "HoldAndPush",
    "InteractiveTarget",
    "Joint",
    "JointLimits",
    "JointMotion",
    "JointPhysics",
    "SimulatedArm",
    "Sine",
    "SpringTerm",
    "Trajectory",
    "WallTerm",
    "ZeroModel",
    "get_arm",
    "hard_block",
    "model_from_dict",
    "model_from_json",
    "soft_block",
]
