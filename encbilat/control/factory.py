"""Build one side's controllers (one per joint of the arm) in plaintext or encrypted mode.

Switching between the two is this one configuration value; the rest of the program sees
only :class:`~encbilat.control.interface.JointController`.

Example:
    >>> from encbilat.control import SEED_PITCH, SEED_YAW, controller_matrix
    >>> from encbilat.control.factory import build_side_controllers
    >>> phis = {"yaw": controller_matrix(SEED_YAW, 0.02),
    ...         "pitch": controller_matrix(SEED_PITCH, 0.02)}
    >>> ctrls = build_side_controllers("plain", "leader", phis)
    >>> sorted(ctrls), ctrls["yaw"].role
    (['pitch', 'yaw'], 'leader')
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from encbilat.control.interface import JointController, Role
from encbilat.control.plain import PlainJointController, check_role
from encbilat.errors import ConfigError
from encbilat.steprow import JOINTS

__all__ = ["JOINTS", "MODES", "Mode", "SideKeys", "build_side_controllers"]

Mode = Literal["plain", "encrypted"]
MODES: tuple[str, ...] = ("plain", "encrypted")


@dataclass(frozen=True)
class SideKeys:
    """The keys one side's plant holds.

    Attributes:
        own: this side's :class:`encbilat.crypto.KeyPair` (secret stays on the plant side).
        peer_public: the peer's public key; what this side sends is encrypted under it.
    """

    own: Any
    peer_public: Any

    def __repr__(self) -> str:  # never show key material
        return f"SideKeys(own=<KeyPair epoch={getattr(self.own, 'epoch', '?')}>, peer_public=...)"


def build_side_controllers(
    mode: Mode,
    role: Role,
    phis: Mapping[str, npt.ArrayLike],
    *,
    keys: SideKeys | None = None,
    gamma_c: float = 1e16,
    gamma_p: float = 1e16,
    xi_bounds: Mapping[str, npt.NDArray[np.float64]] | None = None,
    shadow: bool = True,
    joints: Sequence[str] | None = None,
    shared_columns: tuple[int, ...] | None = None,
) -> dict[str, JointController]:
    """One controller per joint of the arm (``joints``; default the keys of ``phis``, in
    their order) for one side.

    Args:
        mode: "plain" (numpy/float) or "encrypted" (ElGamal, seed §IV).
        role: "leader" or "follower".
        phis: Φ per joint, keyed by joint name (every name of ``joints``).
        keys: required for "encrypted": this side's key pair and the peer's public key.
        gamma_c, gamma_p: encoding scales of parameters and signals (encrypted only).
        xi_bounds: per joint |ξ| bounds for the overflow check (encrypted only); see
            :func:`~encbilat.control.signal_bounds`.
        shadow: encrypted only: run a plaintext shadow to report δ_k.
        joints: the arm's joint names, in order (default: ``phis``' keys).
        shared_columns: encrypted only: ``()`` gives θ_own and τ̂_e,own their own
            randomizers (default: the controller's, reusing the cross values').

    Raises:
        ConfigError: unknown mode, missing joint, missing keys.
        OverflowRiskError: (encrypted) γ_c γ_p Φ ξ could overflow the plaintext space.
    """
    if mode not in MODES:
        raise ConfigError(f"mode: expected one of {list(MODES)}, got {mode!r}")
    check_role(role)
    joints = tuple(phis) if joints is None else tuple(joints)
    if not joints:
        raise ConfigError("phis: expected a controller matrix for at least one joint")
    missing = [j for j in joints if j not in phis]
    if missing:
        raise ConfigError(f"phis: missing joint(s) {missing}; expected keys {list(joints)}")
    if mode == "plain":
        return {j: PlainJointController(phis[j], role) for j in joints}
    if keys is None:
        raise ConfigError(
            "keys: mode 'encrypted' needs SideKeys(own=KeyPair, peer_public=PublicKey); "
            "fix: KeyPair.generate(get_group(name)) for each side and exchange the public keys"
        )
    try:
        enc = importlib.import_module("encbilat.control.encrypted")
    except ImportError as exc:
        raise ConfigError(
            f"mode 'encrypted' is not available: cannot import encbilat.control.encrypted ({exc})"
        ) from exc
    ctrls: dict[str, JointController] = {}
    for j in joints:
        ctrls[j] = enc.EncryptedJointController(
            np.asarray(phis[j], dtype=float),
            role,
            own_keypair=keys.own,
            peer_public_key=keys.peer_public,
            gamma_c=gamma_c,
            gamma_p=gamma_p,
            xi_bound=None if xi_bounds is None else xi_bounds[j],
            shadow=shadow,
            joint=j,
            **({} if shared_columns is None else {"shared_columns": shared_columns}),
        )
    return ctrls
