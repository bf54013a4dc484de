"""The one safety-state enum: its encodings stay what records, packets and the console read."""

from __future__ import annotations

import pytest

from encbilat.link import NodeStateCode
from encbilat.node.safety import SafetyMonitor
from encbilat.node.safety import SafetyState as NodeSafetyState
from encbilat.safety_state import NODE_STATES, SafetyState


def test_one_enum_everywhere() -> None:
    assert NodeSafetyState is SafetyState
    import encbilat.link.packet as packet
    import encbilat.safety_state as ss

    assert packet.NodeStateCode is ss.NodeStateCode is NodeStateCode


def test_encodings_unchanged() -> None:
    # record column codes (stored runs and exports hold these)
    assert [s.code for s in NODE_STATES] == [0, 1, 2, 3]
    assert [s.value for s in NODE_STATES] == ["running", "safe_hold", "estop", "stopped"]
    # heartbeat byte: an e-stopped node reports a hold to its peer, as before
    assert [int(s.wire) for s in NODE_STATES] == [2, 3, 3, 4]
    for s in NODE_STATES:
        assert SafetyState.from_code(s.code) is s
    assert SafetyState.NORMAL.value == "normal"  # the server's latch (console reads it)


def test_bad_codes_and_latch_are_refused() -> None:
    with pytest.raises(ValueError, match=r"expected 0\.\.3"):
        SafetyState.from_code(7)
    with pytest.raises(ValueError, match="latch"):
        _ = SafetyState.NORMAL.code
    with pytest.raises(ValueError, match="latch"):
        _ = SafetyState.NORMAL.wire


def test_worst_and_monitor() -> None:
    assert SafetyState.worst(["running", None]) is SafetyState.RUNNING
    assert SafetyState.worst(["safe_hold", "running"]) is SafetyState.SAFE_HOLD
    assert SafetyState.worst(["safe_hold", "estop"]) is SafetyState.ESTOP
    m = SafetyMonitor()
    m.estop(3)
    assert m.state.code == 2 and m.state.wire == NodeStateCode.SAFE_HOLD
