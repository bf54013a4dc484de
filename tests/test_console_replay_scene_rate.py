"""``scene_hz`` back-off: a deliberately slow viewer of the relayed scene lowers the live
scene's feed rate, which recovers when the viewer catches up (real Scene, real uvicorn
relay, a real websocket client that stops reading). No timing asserts: the test waits
for the back-off state to change."""

from __future__ import annotations

import asyncio
import socket
import time

import numpy as np
import pytest
import websockets
import websockets.exceptions
from fastapi import FastAPI, HTTPException
from starlette.requests import HTTPConnection
from test_scene_relay import serve

from server.scene import Scene
from server.scene_rate import SceneRate
from server.scene_wire import VISER_SUBPROTOCOL, encode_client_message
from server.viser_proxy import mount_viser

TOKEN = "Bearer rate-test-token"


def require(conn: HTTPConnection) -> None:
    if conn.headers.get("authorization") != TOKEN:
        raise HTTPException(status_code=401, detail="not authenticated")


async def slow_client(url: str) -> websockets.ClientConnection:
    """A client with a tiny receive buffer that reads nothing until told to."""
    host, port = url.removeprefix("ws://").split("/")[0].split(":")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, int(port)))
    sock.setblocking(False)
    ws = await websockets.connect(url, sock=sock, subprotocols=[VISER_SUBPROTOCOL],
                                  additional_headers={"Authorization": TOKEN},
                                  max_queue=1, max_size=None, compression=None)
    await ws.send(encode_client_message(
        "ViewerCameraMessage", wxyz=[1.0, 0, 0, 0], position=[1.0, 0, 0.6], fov=1.0,
        near=0.01, far=100.0, image_height=480, image_width=640, look_at=[0, 0, 0.2],
        up_direction=[0, 0, 1.0]))
    return ws


async def wait_for(cond, what: str, timeout_s: float = 60.0, tick=None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if tick is not None:
            tick()
        if cond():
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def heavy_update(scene: Scene, i: int) -> None:
    """A burst of scene traffic (a large point cloud) to fill a client's buffers fast."""
    pts = np.random.default_rng(i).random((40_000, 3), dtype=np.float32)
    scene.server.scene.add_point_cloud("/load", points=pts, colors=(200, 200, 200),
                                       point_size=0.001)
    scene.update({"theta_l_yaw": 0.001 * i}, force=True)


@pytest.fixture()
def scene():
    sc = Scene(port=0)
    sc.start_feed(lambda: None, rate_hz=40.0)
    yield sc
    sc.close()


def test_slow_client_backs_the_scene_rate_off_and_it_recovers(scene: Scene) -> None:
    rate = SceneRate(40.0, min_hz=2.0, lag_high_s=0.3, lag_low_s=0.1, hold_s=0.2,
                     recover_s=0.5, max_backlog_bytes=512 * 1024 * 1024)
    rate.on_change = lambda hz: setattr(scene, "feed_rate_hz", hz)
    app = FastAPI()
    mount_viser(app, scene, require, rate=rate)

    async def go() -> None:
        with serve(app) as addr:
            ws = await slow_client(f"ws://{addr}/viser")
            try:
                i = [0]

                def load() -> None:
                    i[0] += 1
                    heavy_update(scene, i[0])

                await wait_for(lambda: rate.backoffs >= 1, "the rate to back off", tick=load)
                st = rate.state()
                assert st["level"] >= 1 and st["lagging"] == 1
                assert st["rate_hz"] < 40.0 and scene.feed_rate_hz == st["rate_hz"]
                scene.server.scene.remove_by_name("/load")
                # the client catches up: it reads everything queued for it
                reader_done = asyncio.Event()

                async def drain() -> None:
                    try:
                        while not reader_done.is_set():
                            await asyncio.wait_for(ws.recv(), 5.0)
                    except (TimeoutError, websockets.exceptions.ConnectionClosed):
                        pass

                task = asyncio.create_task(drain())
                await wait_for(lambda: rate.level == 0 and rate.recoveries >= 1,
                               "the rate to recover", timeout_s=120)
                assert scene.feed_rate_hz == 40.0 and rate.state()["lagging"] == 0
                reader_done.set()
                task.cancel()
            finally:
                await ws.close()
            await wait_for(lambda: rate.state()["clients"] == 0, "the client to be released")

    asyncio.run(asyncio.wait_for(go(), 240))


def test_client_too_far_behind_is_disconnected_to_resync(scene: Scene) -> None:
    rate = SceneRate(40.0, lag_high_s=1000.0, lag_low_s=0.0,
                     max_backlog_bytes=2 * 1024 * 1024)
    app = FastAPI()
    mount_viser(app, scene, require, rate=rate)

    async def go() -> None:
        with serve(app) as addr:
            ws = await slow_client(f"ws://{addr}/viser")
            i = [0]

            def load() -> None:
                i[0] += 1
                heavy_update(scene, i[0])

            await wait_for(lambda: rate.disconnects >= 1, "the backlog disconnect", tick=load)
            # the client, reading again, finds the 1013 close ("try again later")
            with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
                while True:
                    await asyncio.wait_for(ws.recv(), 30)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1013

    asyncio.run(asyncio.wait_for(go(), 240))


def test_rate_controller_policy() -> None:
    now = [0.0]
    changes: list[float] = []
    r = SceneRate(50.0, min_hz=5.0, lag_high_s=0.5, lag_low_s=0.1, hold_s=1.0,
                  recover_s=3.0, on_change=changes.append, clock=lambda: now[0])
    r.report("a", 0.0)
    assert r.rate_hz == 50.0 and not changes
    r.report("a", 0.8)
    assert r.rate_hz == 25.0
    r.report("a", 0.9)  # within hold_s: no second step yet
    assert r.rate_hz == 25.0
    for _ in range(5):
        now[0] += 1.0
        r.report("a", 2.0)
    assert r.rate_hz == 5.0  # floor
    now[0] += 1.0
    r.report("a", 0.05)  # caught up, but not for recover_s yet
    assert r.rate_hz == 5.0
    now[0] += 3.0
    r.report("a", 0.0)
    assert r.rate_hz > 5.0 and r.recoveries == 1
    r.report("b", 5.0)  # another client lags: backs off again after hold_s
    now[0] += 1.0
    r.report("b", 5.0)
    assert r.state()["lagging"] == 1
    r.release("b")
    assert r.state()["clients"] == 1 and r.state()["lagging"] == 0
    assert changes[0] == 25.0 and changes[-1] == r.rate_hz
    with pytest.raises(ValueError):
        SceneRate(0.0)
