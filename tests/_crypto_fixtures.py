"""Shared helpers for the crypto tests (not a conftest: conftest.py is shared)."""

from __future__ import annotations

import functools

import numpy as np

from encbilat.crypto import Group, generate_group, get_group

GAMMA = 1e16


@functools.cache
def group128() -> Group:
    """One fresh 128-bit (insecure) group per test session."""
    return generate_group(128)


def group(name: str) -> Group:
    return group128() if name == "safe-128" else get_group(name)


def seed_like_phi(rng: np.random.Generator, *, dense: bool = False) -> np.ndarray:
    """7×11 Φ with the seed's magnitudes (|Φ_ij| in 1e-3..3, some structural zeros)."""
    mag = 10.0 ** rng.uniform(-3, np.log10(3.0), size=(7, 11))
    phi = mag * rng.choice([-1.0, 1.0], size=(7, 11))
    if not dense:
        phi[rng.random((7, 11)) < 0.3] = 0.0
        phi[0, 0] = 0.0
    return phi


XI_BOUND = np.array([1.0, 50.0, 5.0, 5.0, 3.0, 2.5, 2.5, 20.0, 2.0, 2.0, 2.0])


def seed_like_xi(rng: np.random.Generator) -> np.ndarray:
    """ξ within :data:`XI_BOUND` (angles in rad, ω in rad/s, currents in A, torques in Nm)."""
    return rng.uniform(-1.0, 1.0, size=11) * XI_BOUND
