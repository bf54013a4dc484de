"""Attacks on a real lab server running real-time trials (two real node processes).

* The Viser scene's own port: a direct local client gets nothing (HTTP and WebSocket
  refused before the handshake, with or without a guessed key), so it can neither
  press E-STOP nor drag the leader; through the relay a viewer only watches, an
  operator's E-STOP works.
* File modes: the database and its WAL, node directories, configs, logs and records
  are owner-only.
* Secrets: no token, session secret or link secret in the database, the logs, the node
  directories, or the nodes' ``/proc/<pid>/cmdline`` and ``environ``.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import socket
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import viser
import websockets
import websockets.exceptions
from test_server_fakes import LabServer, wait_for, wait_run

from encbilat.plant.kinematics import forward
from server.auth import SESSION_COOKIE
from server.scene import SCENE_KEY_HEADER, default_T_world_base
from server.scene_wire import VISER_SUBPROTOCOL, ViserWireClient, encode_client_message

RT = {"kind": "realtime", "mode": "encrypted", "group": "safe-128", "period_s": 0.01}


# ``lab``: the real lab server of tests/conftest.py (one per module).


@pytest.fixture(scope="module")
def op_token(lab: LabServer) -> str:
    return lab.make_token("operator", "rt-operator")


@pytest.fixture(scope="module")
def op(lab: LabServer, op_token: str) -> Iterator[httpx.Client]:
    with lab.client(op_token) as c:
        yield c


def scene_port(lab: LabServer) -> int:
    line = next(ln for ln in lab.lines if "3D scene on" in ln)
    m = re.search(r"127\.0\.0\.1:(\d+)", line)
    assert m, line
    return int(m.group(1))


def _drag_frames(yaw: float, pitch: float) -> list[bytes]:
    p = [float(v) for v in forward(yaw, pitch) + default_T_world_base("leader")[:3, 3]]
    return [
        encode_client_message("TransformControlsDragStartMessage", name="/target", owner=""),
        encode_client_message("TransformControlsUpdateMessage", name="/target",
                              wxyz=[1.0, 0.0, 0.0, 0.0], position=p, owner=""),
        encode_client_message("TransformControlsDragEndMessage", name="/target", owner=""),
    ]


def _raw_handshake(port: int, extra: str = "") -> bytes:
    """A hand-written WebSocket upgrade, then drag frames; returns all the answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                   "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                   f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {VISER_SUBPROTOCOL}"
                   f"\r\n{extra}\r\n").encode())
        s.settimeout(10)
        data = s.recv(65536)  # the answer comes before anything else is read
        try:
            for frame in _drag_frames(-0.9, 0.5):
                s.sendall(frame)
            while chunk := s.recv(65536):
                data += chunk
        except (TimeoutError, ConnectionResetError, BrokenPipeError):
            pass
        return data


def test_direct_scene_port_gets_nothing(lab: LabServer, op: httpx.Client,
                                        op_token: str) -> None:
    port = scene_port(lab)
    viewer = lab.make_token("viewer", "rt-viewer")
    rid = int(op.post("/runs", json={"scenario": "free-motion", **RT, "duration_s": 60,
                                     "overrides": {"trajectory": "interactive",
                                                   "environment": "soft"}}).json()["id"])
    relay = lab.url.replace("http://", "ws://") + "/viser"
    try:
        wait_for(lambda: op.get(f"/runs/{rid}").json()["n_samples"] > 20, timeout=60)
        # HTTP: no client page, no scene.
        for headers in ({}, {SCENE_KEY_HEADER: "guess"}, {"Authorization": f"Bearer {op_token}"}):
            r = httpx.get(f"http://127.0.0.1:{port}/", headers=headers, timeout=10)
            assert r.status_code == 403 and b"root" not in r.content, headers

        async def direct(headers: dict[str, str]) -> int:
            with pytest.raises(websockets.exceptions.InvalidStatus) as info:
                async with ViserWireClient(f"ws://127.0.0.1:{port}", headers) as c:
                    for frame in _drag_frames(-0.9, 0.5):
                        await c._ws.send(frame)
            return int(info.value.response.status_code)

        for headers in ({}, {SCENE_KEY_HEADER: "x" * 43}, {SCENE_KEY_HEADER: ""},
                        {"Origin": f"http://127.0.0.1:{port}"}):
            assert asyncio.run(direct(headers)) == 403
        raw = _raw_handshake(port)
        assert raw.startswith(b"HTTP/1.1 403"), raw[:80]
        assert b"101" not in raw.split(b"\r\n", 1)[0]

        # Through the relay, a viewer watches but its E-STOP and drag are dropped.
        async def viewer_tries() -> None:
            async with ViserWireClient(relay, {"Authorization": f"Bearer {viewer}"}) as c:
                await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
                for frame in _drag_frames(-0.9, 0.5):
                    await c._ws.send(frame)
                button = await c.wait_for(lambda m: m["type"] == "GuiButtonMessage")
                await c.send("GuiUpdateMessage", uuid=button["uuid"], updates={"value": True})
                # It does see the scene (both arms in the replayed state).
                names = {m.get("name") for m in c.seen}
                assert {"/arms/leader/yaw", "/arms/follower/yaw"} <= names
                await asyncio.sleep(1.0)

        asyncio.run(viewer_tries())
        assert op.get("/safety").json()["safety"] == "normal"
        assert op.get(f"/runs/{rid}").json()["status"] == "running"

        # An operator through the relay: E-STOP reaches the arms.
        async def operator_estop() -> None:
            async with ViserWireClient(relay, {"Authorization": f"Bearer {op_token}"}) as c:
                button = await c.wait_for(lambda m: m["type"] == "GuiButtonMessage")
                await c.send("GuiUpdateMessage", uuid=button["uuid"], updates={"value": True})
                await asyncio.sleep(0.5)

        asyncio.run(operator_estop())
        assert wait_for(lambda: op.get("/safety").json()["safety"] == "estop", timeout=20)
    finally:
        op.post(f"/runs/{rid}/stop")
        if op.get("/safety").json()["safety"] != "normal":
            op.post("/safety/resume")
    run = wait_run(op, rid, timeout=60)
    # The leader never went where the direct clients and the viewer dragged (-0.9 rad).
    rows = op.get(f"/runs/{rid}/samples", params={"columns": "theta_l_yaw"}).json()["rows"]
    assert rows and min(r[1] for r in rows) > -0.3, min(r[1] for r in rows)
    actors = [e for e in run["events"] if e["kind"] == "estop"]
    assert actors  # the operator's E-STOP only


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def _node_pids(run_dir: Path) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"node" in cmd and any(str(run_dir).encode() in c for c in cmd):
            pids.append(int(d.name))
    return pids


_SECRETISH = re.compile(rb"[A-Za-z0-9_\-]{40,}|[0-9a-fA-F]{32,}")


def test_file_modes_and_no_secrets_anywhere(lab: LabServer, op: httpx.Client,
                                            op_token: str) -> None:
    viewer = lab.make_token("viewer", "scan-viewer")
    login = httpx.post(lab.url + "/api/v1/auth/login", json={"token": viewer})
    assert login.status_code == 200
    session_secret = login.cookies[SESSION_COOKIE]
    secrets_known = [str(lab.admin_token), op_token, viewer, session_secret]
    # The real-time run follows an uploaded trajectory (a ramp to 25° yaw in 2 s): the
    # nodes get a private copy of it, never a client's path.
    up = op.post("/trajectories", params={"name": "ramp"},
                 content="t,theta\n0,0\n2,25\n4,25\n", headers={"Content-Type": "text/csv"})
    assert up.status_code == 201, up.text
    r = op.post("/runs", json={"scenario": "free-motion", **RT, "duration_s": 4,
                               "trajectory_id": up.json()["id"]})
    assert r.status_code == 201, r.text
    rid = int(r.json()["id"])
    run_dir = lab.tmp / "nodes" / f"run-{rid}"
    pids = wait_for(lambda: (lambda p: p if len(p) == 2 else None)(_node_pids(run_dir)),
                    timeout=30)
    procs: dict[int, dict[str, bytes]] = {}
    for pid in pids:
        procs[pid] = {"cmdline": Path(f"/proc/{pid}/cmdline").read_bytes(),
                      "environ": Path(f"/proc/{pid}/environ").read_bytes()}
    run = wait_run(op, rid, timeout=90)
    assert run["status"] == "completed", run
    batch = wait_run(op, op.post("/runs", json={"scenario": "free-motion", "mode": "plain",
                                                "duration_s": 0.3}).json()["id"])
    assert batch["status"] == "completed"

    # -- file modes ---------------------------------------------------------------------
    db = lab.db
    for p in (db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")):
        if p.exists():
            assert _mode(p) == 0o600, (p, oct(_mode(p)))
    assert _mode(lab.tmp / "nodes") == 0o700
    assert _mode(run_dir) == 0o700
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    assert {"leader.json", "follower.json", "leader.log", "follower.log", "leader.npz",
            "follower.npz", "trajectory.csv"} <= {p.name for p in files}
    rows = op.get(f"/runs/{rid}/samples", params={"columns": "theta_l_yaw"}).json()["rows"]
    assert max(row[1] for row in rows) > 0.2  # the leader followed the uploaded ramp
    for p in files:
        assert _mode(p) == 0o600, (p, oct(_mode(p)))
    assert _mode(lab.recovery) == 0o700

    # -- secrets ------------------------------------------------------------------------
    blobs: dict[str, bytes] = {"server output": "".join(lab.lines).encode()}
    for p in [db, db.with_name(db.name + "-wal"), *files]:
        if p.exists():
            blobs[str(p)] = p.read_bytes()
    for pid, d in procs.items():
        blobs[f"/proc/{pid}/cmdline"] = d["cmdline"]
        blobs[f"/proc/{pid}/environ"] = d["environ"]
    admin_line = f"admin token: {lab.admin_token}".encode()
    for where, blob in blobs.items():
        for s in secrets_known:
            if where == "server output" and s == lab.admin_token:
                # Printed exactly once at first start, by design (never again).
                assert blob.count(s.encode()) == 1 and admin_line in blob
                continue
            assert s.encode() not in blob, (where, s[:8])
    # The link secret goes over the node's stdin only: its config says "pipe", and the
    # nodes' command lines and environments hold nothing secret-shaped of their own.
    for role in ("leader", "follower"):
        cfg = json.loads((run_dir / f"{role}.json").read_text())
        assert cfg["link_secret"] == "pipe"
        assert not [k for k in _walk_keys(cfg) if "secret" in k and k != "link_secret"]
    parent_env = {f"{k}={v}".encode() for k, v in os.environ.items()}
    for pid, d in procs.items():
        assert not _SECRETISH.search(d["cmdline"].replace(str(run_dir).encode(), b"")), \
            d["cmdline"]
        own = [e for e in d["environ"].split(b"\0") if e and e not in parent_env]
        for entry in own:
            name, _, value = entry.partition(b"=")
            assert b"SECRET" not in name.upper() and b"TOKEN" not in name.upper(), entry
            assert not _SECRETISH.fullmatch(value), entry
    # Keys: only public material is stored.
    keys = op.get("/keys/history").json()
    assert keys and all(not any("secret" in k for k in row) for row in keys)


def _walk_keys(obj: Any) -> Iterator[str]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield str(k)
            yield from _walk_keys(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _walk_keys(v)


def test_viser_is_the_pinned_version() -> None:
    # The scene's access check hooks websockets' process_request as viser 1.1.1 calls it
    # (server.scene._gated_viser_serve); a new viser must be re-checked, not trusted.
    assert viser.__version__ == "1.1.1"


def test_scene_fails_closed_if_viser_bypasses_the_hook(monkeypatch: pytest.MonkeyPatch) -> None:
    # A viser that does not start its listener through websockets' serve() (a future
    # version) must not come up unauthenticated: the Scene refuses to start.
    import server.scene as scene_mod
    from encbilat.errors import ConfigError

    stopped: list[bool] = []

    class NoServe:
        def __init__(self, **kwargs: Any) -> None:
            pass

        def stop(self) -> None:
            stopped.append(True)

    monkeypatch.setattr(scene_mod.viser, "ViserServer", NoServe)
    with pytest.raises(ConfigError, match="refusing to expose an unauthenticated scene"):
        scene_mod.Scene(port=0)
    assert stopped == [True]
