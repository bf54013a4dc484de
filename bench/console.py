"""Console benchmark: what an operator's browser gets while a real-time trial runs.

``python bench/console.py --json`` starts a real ``encbilat serve`` on 127.0.0.1 (temp
database) and prints one JSON object with:

- ``pose_fps``: pose updates of the leader's yaw joint per second received by a Viser
  client through the authenticated ``/viser/`` relay;
- ``live_latency_ms``: p50/p99 of (client receipt − the node's telemetry send time) on
  the live WebSocket ``/api/v1/live`` (same host, same clock);
- ``deadline_miss_rate``: the trial's miss rate with no browser and with three headless
  Chromium browsers on the console's Live page (target: no rise);
- ``click_latency_ms``: p50/p99/max and ``n`` (clicks measured) from a click (the input
  event's time stamp) to the first frame painted after the console's visible response
  (a MutationObserver sees it, then a double ``requestAnimationFrame``), all measured in
  the page, with a real-time trial running throughout and one browser on the Live page
  with its 3D scene on — ``--clicks`` (≥ 30) clicks on the live plots' "Signals"
  chooser, which opens and closes (target: p99 ≤ 300 ms). ``click_phase`` says how
  many clicks were sent, seen and measured, and the live scene's back-off state.

Numbers from one run are comparable with each other only (the machine is shared).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # bench/server.py would shadow the server package

from encbilat.labproc import LabProcess  # noqa: E402 - after the path fix-up

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-gpu"]


class Server(LabProcess):
    """``encbilat serve`` in a subprocess, started at construction (admin token read)."""

    def __init__(self, workdir: Path) -> None:
        super().__init__(workdir, db=workdir / "bench.db", recovery_dir=workdir / "rec",
                         cwd=ROOT)
        self.start()
        if not self.token:
            self.stop()
            raise RuntimeError("encbilat serve printed no admin token:\n" + self.log_tail())
        self.headers = {"Authorization": f"Bearer {self.token}"}

    def api(self, method: str, path: str, **kw: Any) -> Any:
        r = httpx.request(method, self.url + "/api/v1" + path, headers=self.headers,
                          timeout=30, **kw)
        if r.status_code >= 400:
            raise RuntimeError(f"{method} {path}: HTTP {r.status_code}: {r.text[:500]}")
        return r.json()


def _run_trial(srv: Server, args: argparse.Namespace) -> tuple[int, dict]:
    run = srv.api("POST", "/runs", json={
        "scenario": "free-motion", "kind": "realtime", "mode": "encrypted",
        "group": args.group, "period_s": args.period_ms / 1000, "duration_s": args.duration,
        **({"force": True} if args.force else {})})
    return int(run["id"]), run


def _wait_run(srv: Server, run_id: int, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = srv.api("GET", f"/runs/{run_id}")
        if run.get("status") in ("completed", "stopped", "failed", "aborted"):
            return run
        time.sleep(0.5)
    raise TimeoutError(f"run {run_id} did not finish")


def _stop_run(srv: Server, run_id: int, timeout: float) -> dict:
    """Stop a run (asking again while it still runs: a busy machine is slow) and wait."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(httpx.HTTPError, RuntimeError):
            run = srv.api("GET", f"/runs/{run_id}")
            if run.get("status") not in ("queued", "running"):
                return run
            srv.api("POST", f"/runs/{run_id}/stop")
        time.sleep(2.0)
    raise TimeoutError(f"run {run_id} did not stop within {timeout:.0f} s")


def _miss_rate(run: dict) -> float | None:
    metrics = run.get("metrics") or {}
    misses = metrics.get("deadline_misses")
    steps = (metrics.get("steps") or run.get("samples") or run.get("sample_count")
             or run.get("n_samples"))
    if misses is None:
        return None
    if not steps:
        duration = float((run.get("config") or {}).get("duration_s") or 0)
        period = float((run.get("config") or {}).get("period_s") or 0.01)
        steps = 2 * duration / period
    else:
        steps = 2 * float(steps)  # both nodes
    return float(misses) / max(steps, 1.0)


async def _measure(srv: Server, seconds: float) -> dict[str, Any]:
    """Live-feed latency and relayed pose rate, concurrently, for ``seconds``."""
    import websockets

    from server.scene_wire import ViserWireClient, decode_server_frame

    latencies: list[float] = []
    poses: list[float] = []
    ws_url = srv.url.replace("http", "ws", 1)

    async def live() -> None:
        async with websockets.connect(ws_url + "/api/v1/live",
                                      additional_headers=srv.headers) as ws:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    raw = await asyncio.wait_for(ws.recv(), max(0.05, end - time.monotonic()))
                except TimeoutError:
                    break
                now = time.time()
                active = (json.loads(raw).get("active") or {})
                sent = active.get("telemetry_wall_time")
                if isinstance(sent, int | float):
                    latencies.append((now - sent) * 1e3)

    async def scene() -> None:
        async with ViserWireClient(ws_url + "/viser/", headers=srv.headers) as c:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    raw = await asyncio.wait_for(c._ws.recv(), max(0.05, end - time.monotonic()))
                except TimeoutError:
                    break
                if isinstance(raw, str):
                    continue
                for m in decode_server_frame(raw):
                    if m.get("type") == "SetOrientationMessage" and \
                            str(m.get("name", "")).endswith("leader/yaw"):
                        poses.append(time.monotonic())

    await asyncio.gather(live(), scene())
    lat = np.array(latencies) if latencies else np.array([np.nan])
    span = (poses[-1] - poses[0]) if len(poses) > 1 else float("nan")
    return {
        "pose_fps": round((len(poses) - 1) / span, 2) if len(poses) > 1 else 0.0,
        "pose_updates": len(poses),
        "live_messages": len(latencies),
        "live_latency_ms": {"p50": round(float(np.nanpercentile(lat, 50)), 2),
                            "p99": round(float(np.nanpercentile(lat, 99)), 2)},
    }


@contextlib.contextmanager
def _browsers(srv: Server, n: int) -> Any:
    """``n`` headless Chromium pages logged in on the console's Live page."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            for _ in range(n):
                page = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
                page.goto(srv.url + "/#/live")
                page.fill("#login-token", srv.token)
                page.click("#login-form button[type=submit]")
                page.wait_for_selector("#who:has-text('·')", timeout=30_000)
            yield browser
        finally:
            browser.close()


# Measured inside the page (no Playwright timing): a capture listener notes the input
# event's time stamp (performance.now() clock, when the browser got the input); a
# MutationObserver on the chooser sees the console's response (the <details> opening or
# closing); the double requestAnimationFrame after that mutation is the first frame that
# shows it. One entry per click that got a visible response, in ms.
_CLICK_PROBE = """(sel) => {
  window.__clickLat = []; window.__clicks = 0;
  const target = document.querySelector(sel);
  let t0 = null;
  document.addEventListener('click', (e) => {
    if (e.target.closest(sel)) { t0 = e.timeStamp; window.__clicks += 1; }
  }, true);
  new MutationObserver(() => {
    if (t0 === null) return;
    const start = t0; t0 = null;
    requestAnimationFrame(() => requestAnimationFrame(() =>
      window.__clickLat.push(performance.now() - start)));
  }).observe(target, { attributes: true, attributeFilter: ['open'], subtree: true });
}"""
_CHOOSER = "#live-chooser"


def _click_latency(srv: Server, args: argparse.Namespace) -> dict[str, Any]:
    """Clicks on the Live page while a real-time trial runs (one browser, 3D scene on).

    The trial runs until every click is done (then it is stopped), so every click
    happens with the trial running. Clicks go through the browser's input pipeline
    (``page.mouse.click`` at the chooser's position, no Playwright actionability wait);
    their latency is measured in the page (see :data:`_CLICK_PROBE`).
    """
    from playwright.sync_api import TimeoutError as PwTimeout
    from playwright.sync_api import sync_playwright

    lost = 0
    scene_state: dict[str, Any] | None = None
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
            page.set_default_timeout(120_000)
            page.goto(srv.url + "/#/live")
            page.fill("#login-token", srv.token)
            page.click("#login-form button[type=submit]")
            page.wait_for_selector(f"{_CHOOSER} summary")
            if page.inner_text("#scene-toggle") == "Show 3D":
                page.click("#scene-toggle")  # measured with the 3D scene on, as users have it
            # long enough for every click; stopped once they are done
            long = argparse.Namespace(**{**vars(args),
                                         "duration": max(args.duration, 600.0)})
            run_id, _ = _run_trial(srv, long)  # after the page is up: it sees the trial
            page.wait_for_function("Number(document.querySelector('#live-plots')"
                                   ".dataset.samples) > 10")
            page.evaluate(_CLICK_PROBE, _CHOOSER)
            box = page.locator(f"{_CHOOSER} summary").bounding_box()
            assert box is not None, "the signal chooser is not on the page"
            x, y = box["x"] + min(20.0, box["width"] / 2), box["y"] + box["height"] / 2
            for n in range(1, args.clicks + 1):
                page.mouse.click(x, y)
                try:
                    page.wait_for_function(f"window.__clickLat.length >= {n - lost}",
                                           timeout=60_000, polling=50)
                except PwTimeout:
                    lost += 1  # no visible response within a minute
                time.sleep(0.15)  # a user's pace, not a flood
            lat = page.evaluate("window.__clickLat")
            seen = int(page.evaluate("window.__clicks"))
            with contextlib.suppress(httpx.HTTPError, RuntimeError):
                scene_state = srv.api("GET", "/scene")["rate"]
        finally:
            browser.close()
    running = srv.api("GET", f"/runs/{run_id}").get("status") == "running"
    run = _stop_run(srv, run_id, 300.0)
    arr = np.array(lat, dtype=float) if lat else np.array([np.nan])
    return {"run_id": run_id, "status": run.get("status"),
            "trial_running_throughout": running,
            "clicks_sent": args.clicks, "clicks_seen_by_page": seen,
            "clicks_measured": len(lat), "clicks_without_response": lost,
            "miss_rate": _miss_rate(run),
            "scene_rate": scene_state,
            "click_latency_ms": {"p50": round(float(np.nanpercentile(arr, 50)), 1),
                                 "p99": round(float(np.nanpercentile(arr, 99)), 1),
                                 "max": round(float(np.nanmax(arr)), 1),
                                 "n": len(lat)}}


def main(argv: list[str] | None = None) -> int:
    """Run the console benchmark; prints JSON with ``--json``."""
    p = argparse.ArgumentParser(prog="bench/console.py", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per trial")
    p.add_argument("--group", default="ffdhe2048", help="key group of the trials")
    p.add_argument("--period-ms", type=float, default=10.0, help="control period")
    p.add_argument("--browsers", type=int, default=3, help="browsers in the loaded phase")
    p.add_argument("--clicks", type=int, default=30, help="clicks in the click-latency phase")
    p.add_argument("--only-clicks", action="store_true", help="only the click-latency phase")
    p.add_argument("--force", action="store_true", help="start the trials even if the "
                   "preflight finds the period too short on this (busy) machine; recorded "
                   "on the runs, and the figures are then not the target configuration's")
    args = p.parse_args(argv)
    if args.clicks < 1:
        p.error("--clicks must be >= 1 (30 or more for a p99)")
    from encbilat.crypto.bench import calibration

    calib = calibration()  # issue 9: every bench JSON starts with the calibration
    with tempfile.TemporaryDirectory(prefix="encbilat-bench-console-") as tmp:
        srv = Server(Path(tmp))
        try:
            phases: dict[str, Any] = {}
            clicks = _click_latency(srv, args)
            if args.only_clicks:
                out = {"benchmark": "console", "group": args.group, "forced": args.force,
                       "period_ms": args.period_ms, "duration_s": args.duration,
                       "click_latency_ms": clicks.pop("click_latency_ms"),
                       "click_phase": clicks}
                print(json.dumps(out) if args.json else out)
                return 0
            run_id, _ = _run_trial(srv, args)
            time.sleep(1.5)  # handshake and pre-roll
            measured = asyncio.run(_measure(srv, max(2.0, args.duration - 4.0)))
            run = _wait_run(srv, run_id, args.duration + 60)
            phases["no_browser"] = {"run_id": run_id, "status": run.get("status"),
                                    "miss_rate": _miss_rate(run)}
            with _browsers(srv, args.browsers):
                run_id, _ = _run_trial(srv, args)
                run = _wait_run(srv, run_id, args.duration + 60)
            phases[f"{args.browsers}_browsers"] = {"run_id": run_id,
                                                   "status": run.get("status"),
                                                   "miss_rate": _miss_rate(run)}
        finally:
            srv.stop()
    out = {"calibration": calib,
           "benchmark": "console", "group": args.group, "period_ms": args.period_ms,
           "forced": args.force,
           "duration_s": args.duration, **measured, "deadline_miss_rate": phases,
           "click_latency_ms": clicks.pop("click_latency_ms"), "click_phase": clicks}
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:20s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
