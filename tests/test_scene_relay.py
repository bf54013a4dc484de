"""The authenticated /viser/ relay: a real uvicorn server in front of a real Scene."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
import viser
import websockets
import websockets.exceptions
from fastapi import FastAPI, HTTPException
from starlette.requests import HTTPConnection

from server.scene import Scene
from server.scene_wire import VISER_SUBPROTOCOL, ViserWireClient
from server.viser_proxy import mount_viser, ws_guard

TOKEN = "Bearer test-operator-token"
AUTH = {"Authorization": TOKEN}


def require_operator(conn: HTTPConnection) -> None:
    """Stand-in for the console's dependency: raises like a FastAPI auth dependency."""
    if conn.headers.get("authorization") != TOKEN:
        raise HTTPException(status_code=401, detail="not authenticated")


@contextlib.contextmanager
def serve(app: FastAPI) -> Iterator[str]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        for _ in range(200):
            if server.started:
                break
            threading.Event().wait(0.05)
        assert server.started, "uvicorn did not start"
        yield f"127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


@pytest.fixture(scope="module")
def scene() -> Iterator[Scene]:
    sc = Scene(port=0)
    yield sc
    sc.close()


@pytest.fixture(scope="module")
def relay(scene: Scene) -> Iterator[str]:
    app = FastAPI()
    mount_viser(app, scene, require_operator)
    with serve(app) as addr:
        yield addr


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30))


def test_index_through_relay_with_auth(scene, relay):
    direct = httpx.get(f"http://127.0.0.1:{scene.port}/",
                       headers={**scene.relay_headers(), "Accept-Encoding": "identity"})
    r = httpx.get(f"http://{relay}/viser/", headers={**AUTH, "Accept-Encoding": "identity"})
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert r.content == direct.content
    assert b'<div id="root">' in r.content
    # gzip from viser is passed through untouched (httpx decodes it here).
    rz = httpx.get(f"http://{relay}/viser/index.html", headers={**AUTH, "Accept-Encoding": "gzip"})
    assert rz.status_code == 200
    assert rz.headers["content-encoding"] == "gzip"
    assert rz.content == direct.content


def test_prefix_without_slash_redirects_and_missing_file_is_404(relay):
    r = httpx.get(f"http://{relay}/viser?x=1", headers=AUTH, follow_redirects=False)
    assert r.status_code == 307
    assert r.headers["location"] == "/viser/?x=1"
    assert httpx.get(f"http://{relay}/viser/nope.js", headers=AUTH).status_code == 404


def test_http_without_auth_is_refused(relay):
    for path in ("/viser/", "/viser", "/viser/index.html"):
        r = httpx.get(f"http://{relay}{path}", follow_redirects=False)
        assert r.status_code == 401, path
        assert r.json()["detail"] == "not authenticated"
    r = httpx.get(f"http://{relay}/viser/", headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 401


@pytest.mark.parametrize("path", ["/viser", "/viser/"], ids=["browser-url", "slash"])
def test_websocket_through_relay_carries_scene_both_ways(scene, relay, path):
    """The browser loading /viser/ connects to ws://host/viser (see viser_proxy docs)."""
    clicked = threading.Event()
    cb = scene.on_estop(clicked.set)

    async def go():
        async with ViserWireClient(f"ws://{relay}{path}", headers=AUTH) as c:
            assert c.subprotocol == VISER_SUBPROTOCOL  # forwarded back from viser
            await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            assert scene.update({"theta_l_yaw": 0.25, "theta_f_pitch": 0.5}, force=True)
            want = [np.cos(0.125), 0.0, 0.0, np.sin(0.125)]
            await c.wait_for(
                lambda m: (
                    m["type"] == "SetOrientationMessage"
                    and m["name"] == "/arms/leader/yaw"
                    and np.allclose(m["wxyz"], want, atol=1e-9)
                )
            )
            # Client → server binary frame through the relay: click the E-STOP.
            button = await c.wait_for(lambda m: m["type"] == "GuiButtonMessage")
            await c.send("GuiUpdateMessage", uuid=button["uuid"], updates={"value": True})
            await asyncio.get_running_loop().run_in_executor(None, clicked.wait, 10)

    try:
        run(go())
    finally:
        scene._estop_cbs.remove(cb)
    assert clicked.is_set()


def test_websocket_without_auth_is_refused(relay):
    async def go():
        for headers in ({}, {"Authorization": "Bearer wrong"}):
            with pytest.raises(websockets.exceptions.InvalidStatus) as info:
                async with ViserWireClient(f"ws://{relay}/viser", headers=headers):
                    pass
            assert info.value.response.status_code in (401, 403)

    run(go())


def test_version_mismatch_close_code_is_forwarded(relay):
    async def go():
        c = ViserWireClient(
            f"ws://{relay}/viser", headers=AUTH, subprotocol="viser-v0.0.0", announce_camera=False
        )
        async with c:
            with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
                await c.wait_for(lambda m: False, timeout=10)
        assert info.value.rcvd is not None
        assert info.value.rcvd.code == 1002

    run(go())


def test_ws_guard_plain_predicate(scene):
    """A plain ``conn -> bool`` check: HTTP 401, WebSocket closed 1008 before accept."""
    app = FastAPI()
    mount_viser(app, lambda: scene.port, ws_guard(lambda conn: conn.cookies.get("s") == "ok"),
                upstream_headers=scene.relay_headers)
    with serve(app) as addr:
        assert httpx.get(f"http://{addr}/viser/").status_code == 401
        ok = httpx.get(f"http://{addr}/viser/", cookies={"s": "ok"})
        assert ok.status_code == 200

        async def go():
            with pytest.raises(websockets.exceptions.InvalidStatus) as info:
                async with ViserWireClient(f"ws://{addr}/viser"):
                    pass
            # Close-before-accept (1008) is sent by uvicorn as an HTTP 403 rejection.
            assert info.value.response.status_code == 403
            async with ViserWireClient(f"ws://{addr}/viser", headers={"Cookie": "s=ok"}) as c:
                await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")

        run(go())


def test_upstream_down_gives_502_and_refuses_ws():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    dead_port = s.getsockname()[1]
    s.close()
    app = FastAPI()
    mount_viser(app, dead_port, require_operator)
    with serve(app) as addr:
        r = httpx.get(f"http://{addr}/viser/", headers=AUTH)
        assert r.status_code == 502
        assert "not reachable" in r.json()["detail"]

        async def go():
            with pytest.raises(websockets.exceptions.InvalidStatus):
                async with ViserWireClient(f"ws://{addr}/viser", headers=AUTH):
                    pass

        run(go())


def test_pinned_viser_client_strips_one_trailing_slash():
    """The relay's /viser (no slash) WebSocket route relies on this client behaviour."""
    assert viser.__version__ == "1.1.1"
    app_tsx = Path(viser.__file__).parent / "client" / "src" / "App.tsx"
    src = app_tsx.read_text(encoding="utf-8")
    assert 'server = server.split("?")[0];' in src
    assert 'if (server.endsWith("/")) server = server.slice(0, -1);' in src
    pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
    assert '"viser==1.1.1"' in pyproject.read_text(encoding="utf-8")


def test_bad_target_and_prefix():
    app = FastAPI()
    with pytest.raises(TypeError, match="Scene, a port int or a callable"):
        mount_viser(app, "8080", require_operator)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="prefix"):
        mount_viser(app, 8080, require_operator, prefix="/viser/")


def test_cross_site_websocket_is_refused(scene):
    app = FastAPI()
    mount_viser(app, scene, require_operator, allowed_origins=("https://console.lab",))
    with serve(app) as addr:

        async def go():
            with pytest.raises(websockets.exceptions.InvalidStatus) as info:
                async with ViserWireClient(
                    f"ws://{addr}/viser", headers={**AUTH, "Origin": "https://evil.example"}
                ):
                    pass
            assert info.value.response.status_code == 403
            for origin in (f"http://{addr}", "https://console.lab"):
                async with ViserWireClient(
                    f"ws://{addr}/viser", headers={**AUTH, "Origin": origin}
                ) as c:
                    await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")

        run(go())


def test_doctests_of_relay_and_wire_modules():
    import doctest

    import server.scene as scene_mod
    import server.scene_wire as wire_mod
    import server.viser_proxy as proxy_mod

    for mod in (proxy_mod, wire_mod, scene_mod):
        result = doctest.testmod(mod)
        assert result.failed == 0, mod.__name__
