"""Role-aware scene frames: a viewer's browser gets the scene's E-STOP disabled.

The relay (:mod:`server.viser_proxy`) already drops every click of a read-only (viewer)
connection, but a shared scene would still *show* the viewer an enabled E-STOP that does
nothing — a false affordance on a safety control. :class:`ViewerFrameFilter` rewrites
the server → browser frames of such a connection: the E-STOP button is created (and
kept) disabled, with a hint that says why. Frames without it pass unchanged.

Wire format of a viser frame (viser 1.1): ``[8 B inner size][8 B compressed size]
[zstd(msgpack {"messages": [...], ...})][padding to 8 B][binary buffers]``.
"""

from __future__ import annotations

from typing import Any

import msgspec.msgpack
import zstandard

__all__ = ["ESTOP_LABEL", "VIEWER_ESTOP_HINT", "ViewerFrameFilter"]

ESTOP_LABEL = "E-STOP"
VIEWER_ESTOP_HINT = ("E-STOP needs the operator role; viewers cannot stop trials "
                     "(see docs/server.md, 'Who may e-stop')")


class ViewerFrameFilter:
    """Per-connection rewriter of server frames for a viewer (keeps the button's uuid)."""

    def __init__(self) -> None:
        self.estop_uuids: set[str] = set()
        self.rewritten = 0
        self._dctx = zstandard.ZstdDecompressor()
        self._cctx = zstandard.ZstdCompressor(level=1)

    def __call__(self, frame: bytes) -> bytes:
        """The frame with the E-STOP disabled (unchanged if it has no E-STOP message)."""
        if len(frame) < 16:
            return frame
        size = int.from_bytes(frame[0:8], "little")
        csize = int.from_bytes(frame[8:16], "little")
        if 16 + csize > len(frame):
            return frame
        try:
            inner = self._dctx.decompress(frame[16:16 + csize], max_output_size=size)
            payload = msgspec.msgpack.decode(inner)
        except (zstandard.ZstdError, msgspec.DecodeError, ValueError):
            return frame
        changed = False
        for m in payload.get("messages", ()) if isinstance(payload, dict) else ():
            if isinstance(m, dict) and self._disable(m):
                changed = True
        if not changed:
            return frame
        self.rewritten += 1
        new_inner = msgspec.msgpack.encode(payload)
        comp = self._cctx.compress(new_inner)
        pad_old = (-(16 + csize)) % 8
        buffers = frame[16 + csize + pad_old:]
        pad_new = (-(16 + len(comp))) % 8
        return b"".join([len(new_inner).to_bytes(8, "little"), len(comp).to_bytes(8, "little"),
                         comp, b"\0" * pad_new, buffers])

    def _disable(self, m: dict[str, Any]) -> bool:
        kind = m.get("type")
        if kind == "GuiButtonMessage":
            props = m.get("props") or {}
            if props.get("label") == ESTOP_LABEL:
                self.estop_uuids.add(str(m.get("uuid")))
                props["disabled"] = True
                props["hint"] = VIEWER_ESTOP_HINT
                m["props"] = props
                return True
        elif kind == "GuiUpdateMessage" and str(m.get("uuid")) in self.estop_uuids:
            updates = m.get("updates")
            if isinstance(updates, dict) and updates.get("disabled") is not True:
                updates["disabled"] = True
                return True
        return False
