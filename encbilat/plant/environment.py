"""Environments on the follower: free space, a hard block (aluminum), a soft block (sponge).

A block is a unilateral spring-damper wall on one joint at a contact angle θ_c; the
follower penetrates it by ``direction·(θ − θ_c)`` when pushed into it ("sink").

Example:
    >>> import math
    >>> from encbilat.plant.environment import hard_block, soft_block
    >>> b = hard_block(math.radians(20))
    >>> b.stiffness >= 100
    True
    >>> round(math.degrees(soft_block(0.0).penetration(math.radians(3))), 6)
    3.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from encbilat.errors import ConfigError
from encbilat.plant.terms import WallTerm

__all__ = ["Block", "FreeSpace", "hard_block", "soft_block"]


@dataclass(frozen=True, slots=True)
class FreeSpace:
    """No contact."""

    def terms(self, t: float) -> None:
        """No external torque (free space)."""
        return None

    def penetration(self, theta: float) -> float:
        """Always 0: there is nothing to press into."""
        return 0.0


@dataclass(frozen=True, slots=True)
class Block:
    """A unilateral spring-damper block.

    Attributes:
        theta_contact: surface angle θ_c in rad.
        stiffness: k in Nm/rad (> 0).
        damping: c in Nm s/rad (≥ 0).
        direction: +1: the block is above θ_c (contact when moving +); −1: below.
        name: label ("aluminum", "sponge", ...).
    """

    theta_contact: float
    stiffness: float
    damping: float = 0.0
    direction: int = 1
    name: str = "block"

    def __post_init__(self) -> None:
        for field, v in (("theta_contact", self.theta_contact), ("damping", self.damping)):
            if not math.isfinite(v):
                raise ConfigError(f"Block.{field}: expected a finite number, got {v!r}")
        if not (math.isfinite(self.stiffness) and self.stiffness > 0):
            raise ConfigError(
                f"Block.stiffness: expected a positive stiffness in Nm/rad, "
                f"got {self.stiffness!r}; "
                "fix: e.g. 300 for aluminum, 4 for a sponge"
            )
        if self.damping < 0:
            raise ConfigError(
                f"Block.damping: expected >= 0 Nm s/rad, got {self.damping!r}; fix: use 0 or more"
            )
        if self.direction not in (1, -1):
            raise ConfigError(f"Block.direction: expected +1 or -1, got {self.direction!r}")

    def terms(self, t: float) -> WallTerm:
        """The wall torque term acting on the joint at time t (one-sided spring-damper)."""
        return WallTerm(self.theta_contact, self.stiffness, self.damping, self.direction)

    def penetration(self, theta: float) -> float:
        """Sink into the block in rad (0 when not in contact)."""
        return max(0.0, self.direction * (theta - self.theta_contact))

    def in_contact(self, theta: float) -> bool:
        """Whether the joint angle theta presses into the block."""
        return self.direction * (theta - self.theta_contact) > 0.0

    def reaction(self, theta: float, omega: float = 0.0) -> float:
        """The reaction τ_e (Nm) the block exerts at (θ, ω)."""
        pen = self.direction * (theta - self.theta_contact)
        if pen <= 0:
            return 0.0
        return self.direction * max(
            0.0, self.stiffness * pen + self.damping * self.direction * omega
        )


def hard_block(
    theta_contact: float, *, stiffness: float = 300.0, damping: float = 0.6, direction: int = 1
) -> Block:
    """An aluminum-like block: stiff (default 300 Nm/rad), well damped."""
    if stiffness < 100.0:
        raise ConfigError(
            f"hard_block: stiffness {stiffness} Nm/rad is not 'hard'; expected >= 100 "
            "(use soft_block or Block for softer environments)"
        )
    return Block(theta_contact, stiffness, damping, direction, "aluminum")


def soft_block(
    theta_contact: float, *, stiffness: float = 4.0, damping: float = 0.05, direction: int = 1
) -> Block:
    """A sponge-like block: soft (default 4 Nm/rad), visible sink under a push."""
    return Block(theta_contact, stiffness, damping, direction, "sponge")
