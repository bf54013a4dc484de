"""ElGamal cryptography for the encrypted controller (seed §IV, DESIGN §4).

One module per concept:

- :mod:`~encbilat.crypto.group` — safe-prime groups (RFC 7919, fresh insecure ones).
- :mod:`~encbilat.crypto.keys` — key pairs, public keys, fingerprints.
- :mod:`~encbilat.crypto.encoding` — reals ↔ quadratic-residue plaintexts.
- :mod:`~encbilat.crypto.ciphertext` — ciphertexts and their wire form.
- :mod:`~encbilat.crypto.reference` — the slow textbook Enc/Dec (test oracle).
- :mod:`~encbilat.crypto.fastexp` — fixed-base window tables.
- :mod:`~encbilat.crypto.encryptor` — pooled fast encryption under one public key.
- :mod:`~encbilat.crypto.matrix` — Enc(Φ) and the untrusted controller side.
- :mod:`~encbilat.crypto.plant` — the trusted plant side (secret key).
- :mod:`~encbilat.crypto.overflow` — the overflow check.
- :mod:`~encbilat.crypto.dynamic` — dynamic keys (key and ciphertext update).

Example (one encrypted controller step, trust split):
    >>> import numpy as np
    >>> grp = get_group("safe-128")            # fresh, insecure demonstration group
    >>> grp.secure
    False
    >>> kp = KeyPair.generate(grp)
    >>> phi = np.array([[1.0, 2.0], [0.0, -1.0]])
    >>> plant = PlantSide(kp, phi, gamma_c=1e6, gamma_p=1e6, xi_bound=np.array([10.0, 10.0]))
    >>> ctrl = ControllerSide(EncryptedMatrix.from_bytes(plant.encrypted_matrix().to_bytes()))
    >>> psi = plant.decrypt_sum(ctrl.multiply(plant.encrypt_inputs(np.array([1.0, 3.0]))))
    >>> np.round(psi, 3).tolist()          # within the quantization bound ~1e-6
    [7.0, -3.0]
"""

from __future__ import annotations

from encbilat.crypto import dynamic, reference
from encbilat.crypto.ciphertext import Ciphertext
from encbilat.crypto.encoding import QR_MAX_STEP, Encoder
from encbilat.crypto.encryptor import Encryptor
from encbilat.crypto.group import GROUP_NAMES, Group, generate_group, get_group
from encbilat.crypto.keys import KeyPair, PublicKey
from encbilat.crypto.matrix import ControllerSide, EncryptedMatrix, Products
from encbilat.crypto.overflow import OverflowReport, check_overflow
from encbilat.crypto.plant import ForeignInput, PlantSide

__all__ = [
    "GROUP_NAMES",
    "QR_MAX_STEP",
    "Ciphertext",
    "ControllerSide",
    "Encoder",
    "EncryptedMatrix",
    "Encryptor",
    "ForeignInput",
    "Group",
    "KeyPair",
    "OverflowReport",
    "PlantSide",
    "Products",
    "PublicKey",
    "check_overflow",
    "dynamic",
    "generate_group",
    "get_group",
    "reference",
]
