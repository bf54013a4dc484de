"""WebSocket ``/api/v1/live``: the active trial's state at ~30 Hz.

Authenticate with the console's session cookie or ``Authorization: Bearer``. Each
message is a :class:`server.live.LiveMessage` (documented in docs/server.md, "Live
feed"), built from the :class:`server.live.LiveHub` snapshot and sent only when it
changed.
"""

from __future__ import annotations

import asyncio
import json
import threading
import weakref

from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect, status

from server import crud
from server.deps import get_ctx, get_principal
from server.live import LiveHub, LiveMessage
from server.origin import normalize_origins, origin_allowed

router = APIRouter(tags=["live"])


@router.websocket("/live")
async def live(websocket: WebSocket) -> None:
    """Stream live state (Origin and auth checked before the handshake is accepted)."""
    ctx = get_ctx(websocket)
    # The app-wide WebSocketOriginGuard refuses foreign origins already; checked here
    # too so this route stays safe if mounted without it.
    if not origin_allowed({k.lower(): v for k, v in websocket.headers.items()},
                          normalize_origins(ctx.settings.allowed_origins)):
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION)
        return
    try:
        await asyncio.to_thread(get_principal, websocket, ctx)
    except HTTPException:
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION)
        return
    await websocket.accept()
    period = 1.0 / ctx.settings.live_hz
    last = -1
    try:
        while True:
            # copied, checked and encoded off the event loop (and once per version for
            # every client): a click's API call is not queued behind the live feed
            version, text = await asyncio.to_thread(_encoded, ctx.hub, last)
            if text is not None:
                last = version
                await websocket.send_text(text)
            await asyncio.sleep(period)
    except (WebSocketDisconnect, RuntimeError):
        return


_CACHE: weakref.WeakKeyDictionary[LiveHub, tuple[int, str]] = weakref.WeakKeyDictionary()
_CACHE_LOCK = threading.Lock()


def _encoded(hub: LiveHub, last: int) -> tuple[int, str | None]:
    """The hub's state as the JSON text of one message, or None if still ``last``."""
    version, snap = hub.snapshot()
    if version == last:
        return version, None
    with _CACHE_LOCK:
        hit = _CACHE.get(hub)
    if hit is not None and hit[0] == version:
        return hit
    msg = crud.clean_json(snap)
    LiveMessage.model_validate(msg)  # refuse an undocumented field loudly
    text = json.dumps(msg)
    with _CACHE_LOCK:
        _CACHE[hub] = (version, text)
    return version, text
