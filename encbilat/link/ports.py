"""The one free-port helper: node pairs, the server's node launcher, benchmarks, tests.

Example:
    >>> port = free_port()
    >>> 0 < port < 65536
    True
"""

from __future__ import annotations

import socket
from typing import Literal

__all__ = ["free_port", "free_udp_port"]


def free_port(host: str = "127.0.0.1", kind: Literal["tcp", "udp"] = "tcp") -> int:
    """A ``kind`` port that was free on ``host`` a moment ago (the OS picks it).

    Another process may take it before the caller binds it; callers that can should
    bind port 0 themselves and pass the socket on instead.
    """
    if kind not in ("tcp", "udp"):
        raise ValueError(f"kind must be 'tcp' or 'udp', got {kind!r}")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    stype = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
    with socket.socket(family, stype) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free on ``host`` a moment ago (``free_port(host, "udp")``)."""
    return free_port(host, "udp")

