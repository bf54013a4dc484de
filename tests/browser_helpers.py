"""Helpers for the console's Playwright tests: a real lab server in a subprocess, the
browser, screenshots.

The server is ``server.app.create_app`` under uvicorn on 127.0.0.1 (a free port, a temp
SQLite file and recovery dir), started by :class:`LabServer` as
``python tests/browser_helpers.py serve ...``. Until the lead wires them into
``create_app``/``encbilat serve``, :func:`build_app` adds — only if the app lacks them —

* ``/vendor/uplot/`` → ``web/node_modules/uplot/dist`` (the console's uPlot),
* the authenticated ``/viser/`` relay (:func:`server.viser_proxy.build_viser_router`) to a
  :class:`server.scene.Scene` fed from the live hub's ``active`` state,
* a real-time backend: :class:`SimRealtimeBackend`, a *test double* of the node
  processes (synthetic sine telemetry at 50 Hz, key epochs, e-stop) so the console's
  live page, key rotation and e-stop are exercised deterministically and cheaply; set
  ``ENCBILAT_TEST_REALTIME=nodes`` to drive the real node processes
  (:class:`server.nodes.NodeBackend`) instead.

Example::

    >>> srv = LabServer(tmp_path).start()          # doctest: +SKIP
    >>> srv.url, srv.token.startswith("ebt_")      # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import math
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
WEB = ROOT / "web"
UPLOT_DIST = WEB / "node_modules" / "uplot" / "dist"
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--disable-gpu"]

SIM_COLUMNS = ["t", "theta_l_yaw", "theta_f_yaw", "theta_l_pitch", "theta_f_pitch",
               "tau_l_yaw", "tau_f_yaw", "tau_l_pitch", "tau_f_pitch",
               "i_l_yaw", "i_f_yaw", "i_l_pitch", "i_f_pitch",
               "delta_l_yaw", "delta_f_yaw", "delta_l_pitch", "delta_f_pitch",
               "compute_ms_l", "compute_ms_f"]


# -- the real-time test double -----------------------------------------------------------
class SimRealtimeBackend:
    """A stand-in for the node processes (``server.realtime.RealtimeBackend``).

    Runs a synthetic free-motion trial in a thread at ``rate_hz`` in wall-clock time:
    the leader follows a sine (yaw ±30° at 0.25 Hz, pitch 45° ± 20° at 0.2 Hz), the
    follower lags it; samples go to the run every 0.2 s, live state to the hub at ~30 Hz.
    Key epochs start at 0 and count up on rotation; fingerprints are random hex (there
    are no keys: this is a test double, not crypto). E-stop stops the trial.
    """

    def __init__(self, rate_hz: float = 50.0, publish_hz: float = 30.0) -> None:
        self.rate_hz, self.publish_hz = rate_hz, publish_hz
        self._lock = threading.Lock()
        self._run: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reason: str | None = None
        self._keys: dict[str, dict[str, Any]] = {}
        self._sink: Any = None
        self._rotations = 0

    def _new_key(self, node: str, epoch: int, group: str) -> dict[str, Any]:
        return {"node": node, "epoch": epoch, "group": group,
                "fingerprint": secrets.token_hex(16),
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}

    def start(self, run_id: int, config: dict[str, Any], sink: Any) -> None:
        with self._lock:
            if self._run is not None:
                raise RuntimeError("a simulated real-time trial is already active")
            self._run, self._sink = run_id, sink
            self._stop.clear()
            self._reason = None
            group = str(config.get("group", "ffdhe2048"))
            self._keys = {n: self._new_key(n, 0, group) for n in ("leader", "follower")}
        for k in self._keys.values():
            sink.key(node=k["node"], epoch=k["epoch"], group=k["group"],
                     fingerprint=k["fingerprint"])
        duration = float(config.get("duration_s") or 10.0)
        self._thread = threading.Thread(target=self._loop, args=(run_id, sink, duration),
                                        name=f"sim-realtime-{run_id}", daemon=True)
        self._thread.start()

    def _sample(self, t: float) -> list[float]:
        w1, w2, lag = 2 * math.pi * 0.25, 2 * math.pi * 0.2, 0.04
        yl, yf = math.radians(30) * math.sin(w1 * t), math.radians(30) * math.sin(w1 * (t - lag))
        pl = math.radians(45) + math.radians(20) * math.sin(w2 * t)
        pf = math.radians(45) + math.radians(20) * math.sin(w2 * (t - lag))
        tl_y, tf_y = -0.05 * math.cos(w1 * t), 0.04 * math.cos(w1 * t)
        tl_p, tf_p = -0.03 * math.cos(w2 * t), 0.025 * math.cos(w2 * t)
        return [t, yl, yf, pl, pf, tl_y, tf_y, tl_p, tf_p,
                0.3 * math.cos(w1 * t), 0.28 * math.cos(w1 * t), 0.5 + 0.1 * math.sin(w2 * t),
                0.49 + 0.1 * math.sin(w2 * t), 1e-14, -2e-14, 3e-15, 1e-14,
                0.2 + 0.02 * math.sin(7 * t), 0.21 + 0.02 * math.cos(5 * t)]

    def _loop(self, run_id: int, sink: Any, duration: float) -> None:
        period, pub_period = 1.0 / self.rate_hz, 1.0 / self.publish_hz
        t0 = time.monotonic()
        buf: list[list[float]] = []
        rows: list[list[float]] = []
        last_flush = last_pub = 0.0
        step = 0
        status = "completed"
        while True:
            now = time.monotonic() - t0
            if self._stop.is_set():
                status = "stopped"
                break
            if now >= duration:
                break
            while step * period <= now:
                row = self._sample(step * period)
                buf.append(row)
                rows.append(row)
                step += 1
            if now - last_pub >= pub_period and rows:
                last_pub = now
                s = dict(zip(SIM_COLUMNS, rows[-1]))
                k = self._keys
                sink.state({**s, "status": "running", "progress": min(1.0, now / duration),
                            "epoch_l": k["leader"]["epoch"], "epoch_f": k["follower"]["epoch"],
                            "fingerprint_l": k["leader"]["fingerprint"],
                            "fingerprint_f": k["follower"]["fingerprint"],
                            "counters": {"deadline_misses": 0, "stale_inputs": 0,
                                         "rejected": {"mac": 0, "replay": 0}}})
            if now - last_flush >= 0.2 and buf:
                last_flush = now
                sink.samples(SIM_COLUMNS, np.array(buf))
                buf = []
            time.sleep(period / 2)
        if buf:
            sink.samples(SIM_COLUMNS, np.array(buf))
        arr = np.array(rows) if rows else np.zeros((0, len(SIM_COLUMNS)))
        metrics: dict[str, Any] = {}
        if arr.shape[0]:
            c = {name: arr[:, i] for i, name in enumerate(SIM_COLUMNS)}
            metrics = {
                "tracking_error_max_deg": {
                    "yaw": float(np.degrees(np.abs(c["theta_f_yaw"] - c["theta_l_yaw"]).max())),
                    "pitch": float(np.degrees(
                        np.abs(c["theta_f_pitch"] - c["theta_l_pitch"]).max()))},
                "free_tau_f_max_nm": float(np.abs(c["tau_f_yaw"]).max()),
                "quantization_error_max_a": 2e-14,
                "compute_ms_mean": {"leader": float(c["compute_ms_l"].mean()),
                                    "follower": float(c["compute_ms_f"].mean())},
                "deadline_misses": 0, "steps": int(arr.shape[0]),
            }
        with self._lock:
            self._run = None
            reason = self._reason if status == "stopped" else None
        sink.finished(status=status, reason=reason, metrics=metrics)

    def _halt(self, reason: str) -> None:
        with self._lock:
            if self._run is None:
                return
            self._reason = reason
            thread = self._thread
        self._stop.set()
        if thread is not None and thread is not threading.current_thread():
            thread.join(10.0)

    def stop(self, reason: str) -> None:
        self._halt(reason)

    def estop(self) -> None:
        self._halt("e-stop: arm currents cut, arms in the safe state")

    def resume(self) -> None:
        """Nothing to resume: an e-stop ends the simulated trial."""

    def rotate_keys(self, node: str) -> list[dict[str, Any]]:
        with self._lock:
            if self._run is None:
                from server.realtime import RealtimeUnavailable

                raise RealtimeUnavailable("no simulated real-time trial is active")
            nodes = ("leader", "follower") if node == "both" else (node,)
            out = []
            for n in nodes:
                old = self._keys[n]
                self._keys[n] = self._new_key(n, int(old["epoch"]) + 1, str(old["group"]))
                out.append(dict(self._keys[n]))
            sink = self._sink
        if sink is not None:
            sink.event({"kind": "key_rotation", "detail": {"nodes": list(nodes)}})
        return out

    def key_status(self) -> list[dict[str, Any]]:
        with self._lock:
            return [dict(k) for k in self._keys.values()] if self._run is not None else []

    def active_run(self) -> int | None:
        return self._run


# -- the app with the console's wiring ---------------------------------------------------
def _has_route(app: Any, prefix: str) -> bool:
    return any(getattr(r, "path", "").startswith(prefix) for r in app.router.routes)


def build_app(db_path: Path, recovery_dir: Path, port: int) -> tuple[Any, Any]:
    """``create_app`` plus (if missing) the uPlot mount, the /viser/ relay and a scene."""
    from fastapi.staticfiles import StaticFiles
    from starlette.routing import Mount

    from server.app import create_app
    from server.settings import Settings

    settings = Settings(db_path=db_path, recovery_dir=recovery_dir, port=port,
                        web_dir=WEB, log_level="warning")
    realtime: Any
    if os.environ.get("ENCBILAT_TEST_REALTIME", "sim") == "nodes":
        from server.nodes import NodeBackend  # the real node processes

        realtime = NodeBackend(db_path.parent / "nodes", recovery_dir)
    else:
        realtime = SimRealtimeBackend()
    app = create_app(settings, realtime=realtime)
    front: list[Any] = []
    if not _has_route(app, "/vendor/uplot"):
        front.append(Mount("/vendor/uplot", StaticFiles(directory=UPLOT_DIST), name="uplot"))
    scene = None
    if not _has_route(app, "/viser"):
        from server.deps import get_ctx, get_principal
        from server.scene import Scene
        from server.viser_proxy import build_viser_router, ws_guard

        scene = Scene(port=0, max_rate_hz=30.0)
        # frame both arms (viser's default camera at (3, 3, 3) shows them tiny)
        scene.server.initial_camera.position = (0.9, 0.12, 0.5)
        scene.server.initial_camera.look_at = (0.0, 0.12, 0.12)
        hub = app.state.ctx.hub

        def telemetry() -> dict[str, Any] | None:
            snap = hub.snapshot()[1]
            active = dict(snap.get("active") or {})
            if snap.get("safety") not in (None, "normal"):
                active["safety"] = snap["safety"]  # e-stop / safe hold win
            elif "safety" not in active:
                active["safety"] = "running" if snap.get("active") else "idle"
            return active

        scene.start_feed(telemetry, rate_hz=30.0)
        sup = app.state.ctx.supervisor
        scene.on_estop(lambda: sup.estop(actor="3D scene"))
        if hasattr(realtime, "set_target"):
            scene.on_target(realtime.set_target)
        router = build_viser_router(
            scene, ws_guard(lambda conn: get_principal(conn, get_ctx(conn))))
        front.extend(router.routes)
    # The console's static mount at "/" must stay last (it catches every path).
    app.router.routes[:0] = front
    return app, scene


def _serve(argv: list[str]) -> int:
    import uvicorn

    p = argparse.ArgumentParser(prog="browser_helpers serve")
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--db", type=Path, required=True)
    p.add_argument("--recovery-dir", type=Path, required=True)
    a = p.parse_args(argv)
    app, scene = build_app(a.db, a.recovery_dir, a.port)
    try:
        uvicorn.run(app, host="127.0.0.1", port=a.port, log_level="warning",
                    timeout_graceful_shutdown=5)
    finally:
        if scene is not None:
            scene.close()
    return 0


# -- the server subprocess ---------------------------------------------------------------
def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LabServer:
    """The lab server in a subprocess; ``start()`` waits until it serves, reads the token."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = Path(workdir)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.token = ""
        self.proc: subprocess.Popen[str] | None = None
        self.log: list[str] = []

    def start(self, timeout_s: float = 60.0) -> LabServer:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        cmd = [sys.executable, str(Path(__file__).resolve()), "serve", "--port", str(self.port),
               "--db", str(self.workdir / "lab.db"),
               "--recovery-dir", str(self.workdir / "recovery")]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        ready = threading.Event()

        def reader() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                # keep the log for error messages, without the token itself
                self.log.append(re.sub(r"ebt_\S+", "ebt_<redacted>", line.rstrip()))
                m = re.search(r"admin token: (ebt_\S+)", line)
                if m:
                    self.token = m.group(1)
                if "console at" in line:
                    ready.set()
            ready.set()

        threading.Thread(target=reader, daemon=True).start()
        if not ready.wait(timeout_s) or self.proc.poll() is not None:
            self.stop()
            raise RuntimeError("lab server did not start:\n" + "\n".join(self.log[-40:]))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1.0):
                    break
            except OSError:
                time.sleep(0.1)
        if not self.token:
            self.stop()
            raise RuntimeError("the server printed no admin token:\n" + "\n".join(self.log))
        return self

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


# -- fixtures ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    """One lab server per test module."""
    srv = LabServer(tmp_path_factory.mktemp("lab")).start()
    yield srv
    srv.stop()


_SHARED: dict[str, Any] = {"pw": None, "browser": None, "users": 0}


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    """One headless Chromium per test session (Debian's /usr/bin/chromium).

    Test modules import this fixture (there is no shared conftest), so pytest may hold
    one session-scoped definition per module; they all share this one browser.
    """
    if _SHARED["browser"] is None:
        from playwright.sync_api import sync_playwright

        pw = sync_playwright().start()
        _SHARED["pw"] = pw
        _SHARED["browser"] = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                headless=True)
    _SHARED["users"] += 1
    try:
        yield _SHARED["browser"]
    finally:
        _SHARED["users"] -= 1
        if _SHARED["users"] == 0:
            _SHARED["browser"].close()
            _SHARED["pw"].stop()
            _SHARED["browser"] = _SHARED["pw"] = None


def shot(page: Any, name: str) -> Path:
    """Save a full-page screenshot to ``test-artifacts/<name>.png``."""
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path


def login(page: Any, lab: LabServer, token: str | None = None) -> None:
    """Log in through the console's form and wait for the top bar's user name."""
    page.goto(lab.url + "/#/live")
    page.fill("#login-token", token or lab.token)
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("#who:has-text('·')", timeout=15_000)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    if len(sys.argv) > 1 and sys.argv[1] == "serve":
        raise SystemExit(_serve(sys.argv[2:]))
    raise SystemExit("usage: python tests/browser_helpers.py serve --port P --db F "
                     "--recovery-dir D")
