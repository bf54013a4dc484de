"""WebSocket ``/api/v1/live``: the active trial's state at ~30 Hz.

Authenticate with the console's session cookie or ``Authorization: Bearer``. Each
message is a :class:`server.live.LiveMessage` (documented in docs/server.md, "Live
feed"), built from the :class:`server.live.LiveHub` snapshot and sent only when it
changed.
"""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect, status

from server import crud
from server.deps import get_ctx, get_principal
from server.live import LiveMessage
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
            version, snap = ctx.hub.snapshot()
            if version != last:
                last = version
                msg = crud.clean_json(snap)
                LiveMessage.model_validate(msg)  # refuse an undocumented field loudly
                await websocket.send_text(json.dumps(msg))
            await asyncio.sleep(period)
    except (WebSocketDisconnect, RuntimeError):
        return
