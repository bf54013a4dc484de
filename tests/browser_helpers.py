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

import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from encbilat.labproc import LabProcess
from server.scene_wire import decode_server_frame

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
class LabServer(LabProcess):
    """The lab server in a subprocess; ``start()`` waits until it serves, reads the token."""

    def __init__(self, workdir: Path) -> None:
        super().__init__(workdir, recovery_dir=Path(workdir) / "recovery", cwd=ROOT)

    def start(self, timeout_s: float = 60.0) -> LabServer:
        super().start(timeout_s)
        if not self.token:
            self.stop()
            raise RuntimeError("the server printed no admin token:\n" + self.log_tail())
        return self

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 20.0) -> int:
        return super().stop(sig, timeout_s)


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


def login(page: Any, lab: LabProcess, token: str | None = None, hash_: str = "#/live",
          timeout_ms: float | None = 15_000) -> None:
    """Open ``hash_``, log in through the console's form, wait for the top bar's user name.

    ``timeout_ms=None`` keeps the page's default timeout.
    """
    page.goto(lab.url + "/" + hash_)
    page.fill("#login-token", token or lab.token)
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("#who:has-text('·')",
                           **({} if timeout_ms is None else {"timeout": timeout_ms}))


def api(lab: LabProcess, token: str | None = None) -> Any:
    """An httpx client on the lab's ``/api/v1`` with ``token`` (default: the admin's)."""
    return httpx.Client(base_url=lab.url + "/api/v1", timeout=60.0,
                        headers={"Authorization": f"Bearer {token or lab.token}"})


def logged_in_page(browser: Any, lab: LabProcess, token: str | None = None,
                   hash_: str = "#/live", *, init_script: str = "",
                   timeout_ms: float = 60_000) -> Any:
    """A fresh 1280×900 context and page, logged in at ``hash_``.

    ``init_script`` runs before the console's code (e.g. turning the 3D scene off);
    page errors are collected in ``page.errors``.
    """
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    if init_script:
        ctx.add_init_script(init_script)
    pg = ctx.new_page()
    pg.set_default_timeout(timeout_ms)
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.errors = errors
    login(pg, lab, token, hash_, timeout_ms=None)
    return pg


def on_viser_messages(page: Any, handle: Any, *, on_connect: Any = None) -> None:
    """Call ``handle(message)`` for every Viser message the page's scene iframe receives
    over its ``/viser`` websocket (``on_connect(url)`` once per such socket)."""
    def on_ws(ws: Any) -> None:
        if "/viser" not in ws.url:
            return
        if on_connect is not None:
            on_connect(ws.url)

        def on_frame(payload: Any) -> None:
            if not isinstance(payload, bytes | bytearray):
                return
            try:
                msgs = decode_server_frame(bytes(payload))
            except Exception:
                return
            for m in msgs:
                handle(m)

        ws.on("framereceived", on_frame)

    page.on("websocket", on_ws)
