"""The node's KeyRotation state machine (encbilat.node.rotation), without a network."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from encbilat.node.rotation import KeyRotation, RotationState


@dataclass
class _Key:
    epoch: int


def test_full_cycle_and_retirement_waits_for_the_peer() -> None:
    r = KeyRotation(period_s=0.02, grace_steps=10, max_grace_s=1.0)
    assert r.state is RotationState.IDLE and not r.ready
    r.start(_Key(1))
    assert r.state is RotationState.BUILDING and not r.ready
    with pytest.raises(ValueError, match="building"):
        r.start(_Key(2))  # one rotation at a time
    with pytest.raises(ValueError):
        r.announce(5)  # tables not built yet
    r.built(None)
    assert r.ready
    assert r.announce(50) == 53  # max(3, 30 ms / T) steps ahead
    assert r.state is RotationState.ANNOUNCED and not r.ready
    assert r.reannounce_due(53) and not r.reannounce_due(54) and r.reannounce_due(58)
    r.ack(0)  # an ack for another epoch does not count
    assert r.reannounce_due(58)
    r.ack(1)
    assert not r.reannounce_due(58)
    assert not r.switch_due(52) and r.switch_due(53)
    kp = r.switched(53, old_epoch=0)
    assert kp.epoch == 1 and r.state is RotationState.IDLE
    # grace: 10 steps; then the old key waits for the peer's data under epoch 1,
    # at most 1 s (50 steps) longer
    assert not r.retire_due(62, current_epoch=1)
    assert not r.retire_due(63, current_epoch=1)
    r.note_peer_epoch(0)
    assert not r.retire_due(100, current_epoch=1)
    assert r.retire_due(113, current_epoch=1)  # waited long enough
    r.note_peer_epoch(1)
    assert r.retire_due(63, current_epoch=1)
    assert r.retired() == 0
    assert not r.retire_due(1000, current_epoch=1)


def test_failed_build_returns_to_idle() -> None:
    r = KeyRotation(period_s=0.001, grace_steps=5)
    r.start(_Key(1))
    r.built(RuntimeError("table"))
    assert r.ready and isinstance(r.error, RuntimeError)
    with pytest.raises(ValueError):
        r.announce(3)
    r.fail()
    assert r.state is RotationState.IDLE and r.keypair is None
    r.start(_Key(1))  # a new attempt may start
    r.built(None)
    assert r.announce(0) == 30  # 30 ms at T = 1 ms
