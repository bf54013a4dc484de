"""One side (leader or follower) of a teleoperation session, in real time.

- :mod:`encbilat.node.loop` — :class:`RealtimeNode`, the step loop (deadline-driven,
  watchdog, safe hold, e-stop, key rotation while running);
- :mod:`encbilat.node.config` — :class:`NodeConfig`, the validated JSON config;
- :mod:`encbilat.node.safety` — the safety state machine and its events;
- :mod:`encbilat.node.channel` — the JSON-lines channel to the supervisor;
- :mod:`encbilat.node.plant` — controller matrices, bounds, f̂ and the arm driver;
- :mod:`encbilat.node.cli` — ``encbilat node leader|follower --config FILE``.

Example:
    >>> from encbilat.node import SafetyMonitor, SafetyState
    >>> SafetyMonitor().state is SafetyState.RUNNING
    True
"""

from encbilat.node.config import NodeConfig as NodeConfig
from encbilat.node.loop import RealtimeNode as RealtimeNode
from encbilat.node.safety import Event as Event
from encbilat.node.safety import SafetyMonitor as SafetyMonitor
from encbilat.node.safety import SafetyState as SafetyState

__all__ = ["Event", "NodeConfig", "RealtimeNode", "SafetyMonitor", "SafetyState"]
