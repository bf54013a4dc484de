"""Exceptions raised by encbilat.

Every exception derives from :class:`EncbilatError` *and* from the builtin it refines,
so callers can catch either ``EncbilatError`` or e.g. ``ValueError``.
"""

from __future__ import annotations

__all__ = [
    "CiphertextError",
    "ConfigError",
    "DecodeBoundError",
    "DriverError",
    "EncbilatError",
    "KeyEpochError",
    "OverflowRiskError",
    "PacketError",
    "SafetyFault",
]


class EncbilatError(Exception):
    """Base class of every error raised by encbilat."""


class ConfigError(EncbilatError, ValueError):
    """A configuration value is invalid; the message names the field and the fix."""


class CiphertextError(EncbilatError, ValueError):
    """A ciphertext (or group element) failed validation: range, subgroup or length."""


class OverflowRiskError(EncbilatError, ValueError):
    """A (Φ, γ_c, γ_p, signal bounds) configuration could overflow the plaintext space."""


class DecodeBoundError(EncbilatError, ArithmeticError):
    """At run time a decoded product left its declared bound (overflow or tampering)."""


class KeyEpochError(EncbilatError, ValueError):
    """A ciphertext or packet names a key epoch that is unknown or retired."""


class PacketError(EncbilatError, ValueError):
    """A packet was rejected; ``reason`` is a short machine-readable tag.

    Reasons used by the link layer: ``length``, ``version``, ``type``, ``session``,
    ``role``, ``mac``, ``replay``, ``stale``, ``ciphertext``, ``epoch``.
    """

    def __init__(self, reason: str, message: str | None = None) -> None:
        self.reason = reason
        super().__init__(message or reason)


class DriverError(EncbilatError, RuntimeError):
    """The arm driver (simulated, remote or hardware) failed or refused a command."""


class SafetyFault(EncbilatError, RuntimeError):
    """A plant-side safety check tripped; the node goes to SAFE_HOLD."""
