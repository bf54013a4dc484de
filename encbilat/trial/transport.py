"""Deprecated home of the step transport: it lives in :mod:`encbilat.link.peer`.

Kept only as a re-export while ``encbilat/trial/runner.py`` (owned by the one-``Side``
change) still imports from here; remove it once the runner imports
:mod:`encbilat.link.peer` directly.
"""

from __future__ import annotations

from encbilat.link.peer import MemoryPeer as MemoryEndpoint
from encbilat.link.peer import StepTransport as Endpoint
from encbilat.link.peer import StepTransportPairFactory as EndpointPairFactory
from encbilat.link.peer import memory_pair as memory_pair

__all__ = ["Endpoint", "EndpointPairFactory", "MemoryEndpoint", "memory_pair"]
