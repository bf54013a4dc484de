"""Helpers for the console's Playwright tests: a real lab server in a subprocess, the
browser, screenshots.

The server is the real ``encbilat serve`` on 127.0.0.1 (a free port, a temp SQLite file
and recovery dir), started by :class:`LabServer`: the console, ``/vendor/uplot/``, the
authenticated ``/viser/`` relay to the 3D scene, and real-time trials as real node
processes.

Example::

    >>> srv = LabServer(tmp_path).start()          # doctest: +SKIP
    >>> srv.url, srv.token.startswith("ebt_")      # doctest: +SKIP
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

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
        cmd = [sys.executable, "-m", "encbilat.cli", "serve", "--port", str(self.port),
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


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """One headless Chromium per test module (Debian's /usr/bin/chromium).

    Module scope on purpose: Playwright's sync API keeps an asyncio loop running in the
    main thread while it is started, which would break every later test that calls
    ``asyncio.run()`` (the scene and relay tests) if it lived for the whole session.
    """
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    try:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()
    finally:
        pw.stop()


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
