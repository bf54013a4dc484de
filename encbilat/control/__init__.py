"""Control math: DOB, RFOB, PD position control, the controller matrix Φ, controllers.

Public names:

- :class:`ControllerParams`, :data:`SEED_YAW`, :data:`SEED_PITCH` — gains and nominal model.
- :func:`controller_matrix` — Φ (7×11) of one joint at period T.
- :class:`PseudoDerivative` — ω from encoder angles (Tustin of g_p s/(s+g_p)).
- :class:`PlainJointController` — the plaintext :class:`JointController`.
- :func:`build_side_controllers`, :class:`SideKeys` — plain/encrypted by configuration.
- :func:`signal_bounds` — |ξ| bounds for the encryption overflow check.

The encrypted controller lives in :mod:`encbilat.control.encrypted` and is imported only
when mode "encrypted" is requested.
"""

from encbilat.control.bilateral import controller_matrix as controller_matrix
from encbilat.control.bilateral import signal_bounds as signal_bounds
from encbilat.control.factory import JOINTS as JOINTS
from encbilat.control.factory import SideKeys as SideKeys
from encbilat.control.factory import build_side_controllers as build_side_controllers
from encbilat.control.interface import JointController as JointController
from encbilat.control.interface import JointOutput as JointOutput
from encbilat.control.interface import PeerMessage as PeerMessage
from encbilat.control.observers import PseudoDerivative as PseudoDerivative
from encbilat.control.observers import dob_discrete as dob_discrete
from encbilat.control.observers import rfob_discrete as rfob_discrete
from encbilat.control.params import SEED_PITCH as SEED_PITCH
from encbilat.control.params import SEED_YAW as SEED_YAW
from encbilat.control.params import ControllerParams as ControllerParams
from encbilat.control.plain import PlainJointController as PlainJointController

__all__ = [
    "JOINTS",
    "SEED_PITCH",
    "SEED_YAW",
    "ControllerParams",
    "JointController",
    "JointOutput",
    "PeerMessage",
    "PlainJointController",
    "PseudoDerivative",
    "SideKeys",
    "build_side_controllers",
    "controller_matrix",
    "dob_discrete",
    "rfob_discrete",
    "signal_bounds",
]
