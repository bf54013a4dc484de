"""A 64-packet sliding replay window (RFC 4303 §3.4.3 style), one per direction.

The window remembers the highest sequence number accepted and which of the 63
numbers below it were seen. A sequence number is fresh if it is above the highest,
or inside the window and not yet seen; anything at or below ``highest − size`` is
treated as a replay (it can no longer be told apart from one).

Example:
    >>> w = ReplayWindow()
    >>> w.check_and_commit(5), w.check_and_commit(3), w.check_and_commit(5)
    (True, True, False)
"""

from __future__ import annotations

from encbilat.errors import ConfigError

__all__ = ["REPLAY_WINDOW", "ReplayWindow"]

REPLAY_WINDOW = 64
"""Default window size (packets)."""


class ReplayWindow:
    """Sliding-window replay detector over 64-bit sequence numbers (0 is never valid)."""

    __slots__ = ("_bitmap", "highest", "size")

    def __init__(self, size: int = REPLAY_WINDOW) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ConfigError(f"replay window size must be an int >= 1, got {size!r}")
        self.size = size
        self.highest = 0
        self._bitmap = 0  # bit i set <=> (highest - i) was seen

    def is_fresh(self, seq: int) -> bool:
        """True if ``seq`` was not seen and is not too old (does not record it)."""
        if seq <= 0:
            return False
        if seq > self.highest:
            return True
        offset = self.highest - seq
        if offset >= self.size:
            return False
        return not (self._bitmap >> offset) & 1

    def commit(self, seq: int) -> None:
        """Record ``seq`` as seen (call only for authenticated packets)."""
        if seq > self.highest:
            shift = seq - self.highest
            self._bitmap = ((self._bitmap << shift) | 1) & ((1 << self.size) - 1)
            self.highest = seq
        else:
            offset = self.highest - seq
            if offset < self.size:
                self._bitmap |= 1 << offset

    def check_and_commit(self, seq: int) -> bool:
        """:meth:`is_fresh` and, if fresh, :meth:`commit`; returns freshness."""
        if not self.is_fresh(seq):
            return False
        self.commit(seq)
        return True
