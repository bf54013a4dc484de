"""Small shared types at the bottom of the layers (errors/types → crypto → control → …).

Example:
    >>> from typing import get_args
    >>> get_args(Role)
    ('leader', 'follower')
"""

from __future__ import annotations

from typing import Literal

__all__ = ["ROLES", "Role"]

#: A side of the teleoperation pair: the leader arm (moved by a person) or the follower.
Role = Literal["leader", "follower"]
#: Both roles, leader first.
ROLES: tuple[Role, Role] = ("leader", "follower")
