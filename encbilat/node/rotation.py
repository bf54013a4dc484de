"""The real-time node's own-key rotation as a small state machine.

States (:class:`RotationState`) of the NEW key:

``IDLE``
    no rotation in progress.
``BUILDING``
    a new key pair exists; its tables and Enc(Φ) are built in slack slices
    (:meth:`KeyRotation.built` is called when they are done or failed).
``ANNOUNCED``
    the key was announced with a switch step; re-announced every 5 steps until the
    peer acknowledges; at the switch step the controllers switch
    (:meth:`KeyRotation.switched`) and the machine is IDLE again.

Independently, the OLD key of the last switch is *retiring*: kept for ``grace_steps``
and until the peer's data comes under the new epoch, at most ``max_grace_s`` longer
(:meth:`KeyRotation.retire_due`), then dropped (:meth:`KeyRotation.retired`).

The machine only keeps state and decides; the node makes the crypto calls
(``prepare_rotation_steps``, ``switch_own_key``, ``retire_old_key``) and the packets.

Example:
    >>> r = KeyRotation(period_s=0.02, grace_steps=10)
    >>> r.start("kp"); r.state.name
    'BUILDING'
    >>> r.built(None); r.announce(step=100)
    103
    >>> r.switch_due(103), r.switched(103, old_epoch=0), r.state.name
    (True, 'kp', 'IDLE')
    >>> r.note_peer_epoch(1); r.retire_due(113, current_epoch=1)
    True
"""

from __future__ import annotations

import enum
import math
from typing import Any

__all__ = ["KeyRotation", "RotationState"]

#: Longest wait (beyond grace_steps) for the peer to use a new key, in seconds.
MAX_GRACE_S = 3.0


class RotationState(enum.Enum):
    """Where the new own key is; see the module docstring."""

    IDLE = "idle"
    BUILDING = "building"
    ANNOUNCED = "announced"


class KeyRotation:
    """State of one node's own-key rotation (see the module docstring).

    Args:
        period_s: the control period T.
        grace_steps: steps the old key stays valid after the switch (at least).
        max_grace_s: longest extra wait for the peer's data under the new epoch.
    """

    def __init__(self, period_s: float, grace_steps: int, max_grace_s: float = MAX_GRACE_S) -> None:
        self.period_s = period_s
        self.grace_steps = grace_steps
        self.max_grace_s = max_grace_s
        self.state = RotationState.IDLE
        self.keypair: Any = None
        self.error: BaseException | None = None
        self.switch_step: int | None = None
        self.acked = False
        self._built = False
        # retirement of the previous key
        self.retiring_epoch: int | None = None
        self.retire_at: int | None = None
        self.retire_by = 0
        self.peer_on_epoch = -1  # newest own-key epoch the peer's data came under

    # ---------------------------------------------------------------- new key
    def start(self, keypair: Any) -> None:
        """IDLE → BUILDING with the new key pair (ValueError in any other state)."""
        if self.state is not RotationState.IDLE:
            raise ValueError(f"key rotation: cannot start while {self.state.value}")
        self.state = RotationState.BUILDING
        self.keypair, self.error = keypair, None
        self.switch_step, self.acked, self._built = None, False, False

    def built(self, exc: BaseException | None) -> None:
        """The slack work for the new key finished (``exc``: it failed)."""
        self._built, self.error = True, exc

    @property
    def ready(self) -> bool:
        """BUILDING and the new key's tables are done (check :attr:`error`)."""
        return self.state is RotationState.BUILDING and self._built

    def fail(self) -> None:
        """BUILDING → IDLE after a failed build (the new key is dropped)."""
        self.state, self.keypair = RotationState.IDLE, None

    def announce(self, step: int) -> int:
        """BUILDING (ready) → ANNOUNCED; returns the switch step (≥ 3 steps, ≥ 30 ms on)."""
        if not self.ready or self.error is not None:
            raise ValueError(f"key rotation: cannot announce while {self.state.value}")
        lead = max(3, math.ceil(0.03 / self.period_s))
        self.switch_step = step + lead
        self.state = RotationState.ANNOUNCED
        return self.switch_step

    def ack(self, epoch: int) -> None:
        """The peer acknowledged ``epoch`` (counts only for the announced key)."""
        if self.state is RotationState.ANNOUNCED and epoch == self.keypair.epoch:
            self.acked = True

    def reannounce_due(self, step: int) -> bool:
        """ANNOUNCED, not acknowledged yet, and a re-announce is due (every 5 steps)."""
        return (self.state is RotationState.ANNOUNCED and not self.acked
                and (step - self.switch_step) % 5 == 0)  # type: ignore[operator]  # fmt: skip

    def switch_due(self, step: int) -> bool:
        """ANNOUNCED and the switch step is reached."""
        return self.state is RotationState.ANNOUNCED and step >= self.switch_step  # type: ignore[operator]

    def switched(self, step: int, old_epoch: int) -> Any:
        """ANNOUNCED → IDLE: the controllers use the new key; the old one starts retiring.

        Returns the new key pair.
        """
        kp = self.keypair
        self.retire_at = step + self.grace_steps
        # The peer moves to our new key once ITS table of it is built (in its slack):
        # keep the old key until its data comes under the new epoch, for at most
        # max_grace_s beyond the grace window.
        self.retire_by = self.retire_at + math.ceil(self.max_grace_s / self.period_s)
        self.peer_on_epoch = -1
        self.retiring_epoch = old_epoch
        self.state, self.keypair, self.switch_step = RotationState.IDLE, None, None
        return kp

    # ---------------------------------------------------------------- old key
    def note_peer_epoch(self, epoch: int) -> None:
        """The peer's data came under our key of ``epoch``."""
        self.peer_on_epoch = max(self.peer_on_epoch, int(epoch))

    def retire_due(self, step: int, current_epoch: int) -> bool:
        """A retiring key may go: grace over and the peer on the new key (or waited enough)."""
        return self.retire_at is not None and step >= self.retire_at and (
            self.peer_on_epoch >= current_epoch or step >= self.retire_by)

    def retired(self) -> int | None:
        """The retiring key was dropped; returns its epoch."""
        epoch, self.retiring_epoch, self.retire_at = self.retiring_epoch, None, None
        return epoch
