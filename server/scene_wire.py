"""Viser's websocket wire format, for browser-less clients (tests, health checks).

Viser 1.1.1 (pinned: ``viser==1.1.1`` in pyproject; client and server must match):

* Subprotocol: the client offers ``viser-v<version>`` (:data:`VISER_SUBPROTOCOL`);
  the server closes with 1002 on a mismatch.
* Server → client, one binary frame per message window::

      [8 B little-endian] decompressed msgpack size
      [8 B little-endian] compressed msgpack size
      [N B] zstd(msgpack({"messages": [...], "timestampSec": t,
                          "binaryBufferLengths": [...]}))
      [padding to 8 B] [binary buffers ...]

  Each message is a dict with ``"type"`` (the Python class name in
  ``viser._messages``) plus its fields.
* Client → server: one binary frame = ``msgpack({"type": ..., **fields})``.

Examples:
    >>> frame = encode_client_message(
    ...     "GuiUpdateMessage", uuid="abc", updates={"value": True})
    >>> isinstance(frame, bytes)
    True
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import msgspec.msgpack
import viser
import zstandard

__all__ = [
    "VISER_SUBPROTOCOL",
    "ViserWireClient",
    "decode_server_frame",
    "encode_client_message",
]

VISER_SUBPROTOCOL = f"viser-v{viser.__version__}"
"""The websocket subprotocol viser's client offers and its server requires."""


def decode_server_frame(frame: bytes) -> list[dict[str, Any]]:
    """Decode one server → client binary frame into its list of message dicts.

    Binary buffers (meshes, point clouds) stay as placeholder dicts
    ``{"__binary_index": i, "dtype": ...}``; pose and GUI messages carry none.

    Raises:
        ValueError: the frame is shorter than its header or its sizes disagree.
    """
    if len(frame) < 16:
        raise ValueError(f"viser frame too short: expected >= 16 bytes, got {len(frame)}")
    size = int.from_bytes(frame[0:8], "little")
    csize = int.from_bytes(frame[8:16], "little")
    if 16 + csize > len(frame):
        raise ValueError(
            f"viser frame truncated: header says {csize} compressed bytes, "
            f"{len(frame) - 16} present"
        )
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + csize], max_output_size=size)
    payload = msgspec.msgpack.decode(inner)
    return list(payload["messages"])


def encode_client_message(type_name: str, **fields: Any) -> bytes:
    """Encode a client → server message the way viser's browser client does.

    Args:
        type_name: message class name, e.g. ``"TransformControlsUpdateMessage"``.
        **fields: the message's fields (tuples/lists for vectors).
    """
    return msgspec.msgpack.encode({"type": type_name, **fields})


class ViserWireClient:
    """A minimal async viser client over ``websockets`` (no browser).

    Args:
        url: ``ws://127.0.0.1:<port>`` (direct) or a relay URL.
        headers: extra handshake headers (e.g. ``Cookie`` / ``Authorization``).
        subprotocol: the subprotocol to offer (default: this viser's version).
        announce_camera: send a camera message on connect, like the browser
            (viser dispatches GUI events only for clients that did).

    Use as ``async with ViserWireClient(url) as c: ...``; :meth:`wait_for` scans
    incoming messages until a predicate matches.
    """

    def __init__(
        self,
        url: str,
        headers: dict[str, str] | None = None,
        *,
        subprotocol: str = VISER_SUBPROTOCOL,
        announce_camera: bool = True,
    ) -> None:
        self.url = url
        self.headers = headers or {}
        self.offered_subprotocol = subprotocol
        self.announce_camera = announce_camera
        self.seen: list[dict[str, Any]] = []
        self._ws: Any = None

    async def __aenter__(self) -> ViserWireClient:
        import websockets

        self._ws = await websockets.connect(
            self.url,
            subprotocols=[self.offered_subprotocol],  # type: ignore[list-item]
            additional_headers=self.headers,
            max_size=50 * 1024 * 1024,
            compression=None,
        )
        if self.announce_camera:
            await self.send_camera()
        return self

    async def send_camera(self) -> None:
        """Send a ``ViewerCameraMessage`` as the browser does right after connecting.

        Viser registers a client (and dispatches its GUI events, e.g. button clicks)
        only after its first camera message.
        """
        await self.send(
            "ViewerCameraMessage",
            wxyz=[1.0, 0.0, 0.0, 0.0],
            position=[1.0, 0.0, 0.6],
            fov=1.0,
            near=0.01,
            far=100.0,
            image_height=480,
            image_width=640,
            look_at=[0.0, 0.0, 0.2],
            up_direction=[0.0, 0.0, 1.0],
        )

    async def __aexit__(self, *exc: object) -> None:
        if self._ws is not None:
            await self._ws.close()

    @property
    def subprotocol(self) -> str | None:
        """The subprotocol the server selected."""
        return None if self._ws is None else self._ws.subprotocol

    async def send(self, type_name: str, **fields: Any) -> None:
        """Send one client → server message."""
        await self._ws.send(encode_client_message(type_name, **fields))

    async def wait_for(
        self, predicate: Callable[[dict[str, Any]], bool], timeout: float = 10.0
    ) -> dict[str, Any]:
        """Return the first message (already seen or new) that satisfies ``predicate``.

        Raises:
            TimeoutError: nothing matched within ``timeout`` seconds.
        """
        for m in self.seen:
            if predicate(m):
                return m
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise TimeoutError("no matching viser message within the timeout")
            raw = await asyncio.wait_for(self._ws.recv(), remaining)
            if isinstance(raw, str):
                continue
            batch = decode_server_frame(raw)
            self.seen.extend(batch)
            for m in batch:
                if predicate(m):
                    return m
