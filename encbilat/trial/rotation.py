"""Lock-step key rotation: both sides rotate their own key every N steps, in step.

The schedule of rotation number m (m = 1, 2, ...), with ``k_s = m * every_steps``,
applied at the *start* of a step, before any side senses or sends:

- step ``k_s`` — **switch**: each side draws ``KeyPair.generate(group, epoch=e + 1)``
  in the same group (no new primes), prepares Enc(Φ) and the tables for it on every
  joint (:meth:`~encbilat.control.encrypted.EncryptedJointController.prepare_rotation`)
  and switches its controllers to it. The peer does not know the new key yet, so what
  it sends in this step is still under the old epoch: the grace path re-encrypts those
  values under the new key as the same integer plaintexts.
- step ``k_s + 1`` — **hand-over**: each side's new public key is given to the peer
  (``set_peer_key``); from now on the peer encrypts under the new epoch.
- step ``k_s + 1 + grace_steps`` — **retire**: each side drops its previous secret
  (``retire_old_key``); a value still under the old epoch is refused with
  :class:`~encbilat.errors.KeyEpochError`.

Everything is synchronous and deterministic (the randomness of the keys does not
change any decoded value), so a run with rotation gives bit-identical currents to one
without. Each transition is reported as a JSON-able event.

Example:
    >>> from encbilat.trial import TrialConfig, run_trial
    >>> res = run_trial(TrialConfig(mode="encrypted", group="safe-128", duration_s=0.2,
    ...                             rotate_every_steps=4, f_model="true"))
    >>> [e["epoch"] for e in res.events if e["event"] == "key_switch"][:2]
    [1, 1]
    >>> int(res.record["key_epoch_l"][-1])
    2
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from encbilat.crypto import KeyPair
from encbilat.errors import ConfigError

__all__ = ["DEFAULT_GRACE_STEPS", "LockStepRotation", "validate_rotation_steps"]

#: Steps the previous key stays usable after the peer was handed the new one.
DEFAULT_GRACE_STEPS = 2
_SIDES = ("leader", "follower")


def validate_rotation_steps(every_steps: Any, grace_steps: int = DEFAULT_GRACE_STEPS) -> None:
    """Check a rotation interval: an int large enough for switch, hand-over and grace.

    Raises:
        ConfigError: not an int, or shorter than ``grace_steps + 2`` steps.

    Example:
        >>> validate_rotation_steps(100)
        >>> validate_rotation_steps(2)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        encbilat.errors.ConfigError: rotate_every_steps: expected an int >= 4 ...
    """
    minimum = grace_steps + 2
    if isinstance(every_steps, bool) or not isinstance(every_steps, int) or every_steps < minimum:
        raise ConfigError(
            f"rotate_every_steps: expected an int >= {minimum} (switch, hand-over and a "
            f"{grace_steps}-step grace must fit between rotations), got {every_steps!r}; "
            "fix: e.g. 100, or None for no rotation"
        )


class LockStepRotation:
    """Drives the rotation schedule of both sides' controllers in a lock-step run.

    Args:
        group: the :class:`~encbilat.crypto.Group` both sides' keys live in.
        every_steps: rotate at steps ``every_steps``, ``2 * every_steps``, ...
        controllers: ``{"leader": {"yaw": ctrl, "pitch": ctrl}, "follower": {...}}``;
            the controllers must be :class:`~encbilat.control.encrypted.EncryptedJointController`.
        grace_steps: steps between hand-over and retiring the previous key.

    Raises:
        ConfigError: bad interval or controllers without rotation support.
    """

    def __init__(
        self,
        group: Any,
        every_steps: int,
        controllers: Mapping[str, Mapping[str, Any]],
        *,
        grace_steps: int = DEFAULT_GRACE_STEPS,
    ) -> None:
        if isinstance(grace_steps, bool) or not isinstance(grace_steps, int) or grace_steps < 1:
            raise ConfigError(f"grace_steps: expected an int >= 1, got {grace_steps!r}")
        validate_rotation_steps(every_steps, grace_steps)
        if set(controllers) != set(_SIDES):
            raise ConfigError(
                f"controllers: expected the sides {list(_SIDES)}, got {sorted(controllers)}"
            )
        for side, ctrls in controllers.items():
            for joint, ctrl in ctrls.items():
                if not all(hasattr(ctrl, m) for m in
                           ("prepare_rotation", "switch_own_key", "set_peer_key",
                            "retire_old_key")):  # fmt: skip
                    raise ConfigError(
                        f"{side}/{joint}: controller {type(ctrl).__name__} cannot rotate keys; "
                        "key rotation needs mode 'encrypted'"
                    )
        self.group = group
        self.every_steps = every_steps
        self.grace_steps = grace_steps
        self._ctrls = {s: dict(controllers[s]) for s in _SIDES}
        self._pending_public: dict[str, Any] = {}
        self._handover_step: int | None = None
        self._retire_step: int | None = None
        self.rotations = 0

    @staticmethod
    def _peer(side: str) -> str:
        return "follower" if side == "leader" else "leader"

    def epoch(self, side: str) -> int:
        """The current epoch of ``side``'s own key."""
        return int(next(iter(self._ctrls[side].values())).epoch)

    def before_step(self, step: int) -> list[dict[str, Any]]:
        """Apply whatever the schedule says for ``step``; returns the events (may be empty)."""

        events: list[dict[str, Any]] = []
        if self._retire_step is not None and step >= self._retire_step:
            for side in _SIDES:
                for ctrl in self._ctrls[side].values():
                    ctrl.retire_old_key()
                events.append({"event": "key_retired", "side": side,
                               "epoch": self.epoch(side) - 1})  # fmt: skip
            self._retire_step = None
        if self._handover_step is not None and step >= self._handover_step:
            for side in _SIDES:
                public = self._pending_public.pop(side)
                for ctrl in self._ctrls[self._peer(side)].values():
                    ctrl.set_peer_key(public)
                events.append({"event": "key_handover", "side": side,
                               "epoch": int(public.epoch)})  # fmt: skip
            self._handover_step = None
            self._retire_step = step + self.grace_steps
        if step > 0 and step % self.every_steps == 0:
            for side in _SIDES:
                new = KeyPair.generate(self.group, epoch=self.epoch(side) + 1)
                for ctrl in self._ctrls[side].values():
                    ctrl.prepare_rotation(new)
                    ctrl.switch_own_key()
                self._pending_public[side] = new.public
                del new  # the controllers' plant sides now hold the only reference
                events.append({"event": "key_switch", "side": side, "epoch": self.epoch(side)})
            self._handover_step = step + 1
            self.rotations += 1
        for e in events:
            e["step"] = step
        return events
