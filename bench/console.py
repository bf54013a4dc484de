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
  "Visible response" is the console showing that the click was taken, here the chooser
  opening or closing (a click on a control that waits for the server shows its pending
  state in the same way, before the server answers); it is stated in the JSON
  (``click_phase.visible_response``);
- ``click_phase.breakdown_ms``: where a click's time goes — ``input_delay`` (input
  event to the page's handler: the main thread was busy), the browser's Event Timing
  split (input delay, handler time, presentation delay to the next painted frame) and
  ``api_round_trip`` (one ``GET /api/v1/scene`` fired from the page at each click:
  what a click that needs the server adds); ``long_tasks`` (> 50 ms main-thread tasks
  per second, by frame: console or scene iframe);
- with ``--profile``: the clicks again with the 3D scene and the live plots on/off,
  a summary of a Chrome trace of the main view (main-thread time by stage and by
  script source) and of py-spy samples of the server (when py-spy is installed).

Numbers from one run are comparable with each other only (the machine is shared).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import subprocess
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
# event's time stamp (performance.now() clock, when the browser got the input) and when
# the page's main thread got to run it (input delay); a MutationObserver on the chooser
# sees the console's response (the <details> opening or closing); the double
# requestAnimationFrame after that mutation is the first frame that shows it. One entry
# per click that got a visible response, in ms. Alongside: the browser's own Event
# Timing entries for the clicks (input delay, handler time, presentation delay to the
# next painted frame), the main thread's long tasks (> 50 ms) and which frame they came
# from (the console or the /viser/ scene iframe), and the round trip of one API call
# (GET /api/v1/scene) fired from the page right after each click.
_CLICK_PROBE = """(sel) => {
  window.__clickLat = []; window.__clicks = 0; window.__inputDelay = [];
  window.__eventTiming = []; window.__longTasks = []; window.__apiRtt = [];
  window.__probeStart = performance.now();
  const target = document.querySelector(sel);
  let t0 = null;
  document.addEventListener('click', (e) => {
    if (!e.target.closest(sel)) return;
    t0 = e.timeStamp; window.__clicks += 1;
    window.__inputDelay.push(performance.now() - e.timeStamp);
    const a = performance.now();
    fetch('/api/v1/scene', { credentials: 'same-origin' })
      .then((r) => r.text()).then(() => window.__apiRtt.push(performance.now() - a))
      .catch(() => {});
  }, true);
  new MutationObserver(() => {
    if (t0 === null) return;
    const start = t0; t0 = null;
    requestAnimationFrame(() => requestAnimationFrame(() =>
      window.__clickLat.push(performance.now() - start)));
  }).observe(target, { attributes: true, attributeFilter: ['open'], subtree: true });
  try {
    new PerformanceObserver((list) => { for (const e of list.getEntries()) {
      if (e.name !== 'click') continue;
      window.__eventTiming.push({ input_delay: e.processingStart - e.startTime,
        processing: e.processingEnd - e.processingStart,
        presentation: e.startTime + e.duration - e.processingEnd, duration: e.duration });
    } }).observe({ type: 'event', durationThreshold: 16 });
  } catch (err) { /* no Event Timing in this browser */ }
  try {
    new PerformanceObserver((list) => { for (const e of list.getEntries()) {
      const a = (e.attribution || [])[0] || {};
      window.__longTasks.push({ start: e.startTime, ms: e.duration,
        frame: a.containerSrc || a.containerName || e.name });
    } }).observe({ type: 'longtask' });
  } catch (err) { /* no Long Tasks API */ }
}"""
_CHOOSER = "#live-chooser"
VISIBLE_RESPONSE = ("first frame painted after the console shows the click was taken "
                    "(the Signals chooser opens or closes), from the input event's time "
                    "stamp; measured in the page")


def _pct(values: list[float]) -> dict[str, Any]:
    """p50/p99/max/n of a list of ms values (NaN when empty)."""
    arr = np.array(values, dtype=float) if values else np.array([np.nan])
    return {"p50": round(float(np.nanpercentile(arr, 50)), 1),
            "p99": round(float(np.nanpercentile(arr, 99)), 1),
            "max": round(float(np.nanmax(arr)), 1), "n": len(values)}


def _set_view(page: Any, scene: bool, plots: bool) -> None:
    """Put the Live page's 3D scene and live plots on or off (as a user would)."""
    if (page.inner_text("#scene-toggle") == "Show 3D") == scene:
        page.click("#scene-toggle")
    if not plots:  # every signal off, as the chooser stores it for this user; reloaded
        page.evaluate("""() => { const who = document.querySelector('#who').textContent;
          const groups = [...document.querySelectorAll('#live-chooser input[data-group]')]
            .map((i) => i.dataset.group);
          for (const k of Object.keys(localStorage)) if (k.startsWith('encbilat.signals.')
              && k.endsWith('.live')) localStorage.removeItem(k);
          const off = Object.fromEntries(groups.map((g) => [g, false]));
          for (const n of who.split(/[\\s·]+/).filter(Boolean))
            localStorage.setItem(`encbilat.signals.${n}.live`, JSON.stringify(off)); }""")
        page.reload()
        page.wait_for_selector(f"{_CHOOSER} summary")


def _trace_summary(path: Path, seconds: float) -> dict[str, Any]:
    """Where the renderer's main thread spent its time in a Chrome trace (ms per s).

    Top-level tasks of the thread that ran the page (``CrRendererMain``), split by the
    script URL of their function calls (console ``/app/`` vs the scene's ``/viser/``
    assets) and by the rendering stages (style, layout, paint, GPU/raster work).
    """
    raw = json.loads(path.read_text())
    events = raw["traceEvents"] if isinstance(raw, dict) else raw
    names = {(e.get("pid"), e.get("tid")): e.get("args", {}).get("name")
             for e in events if e.get("ph") == "M" and e.get("name") == "thread_name"}
    by_thread: dict[str, float] = {}
    main_tids = {k for k, v in names.items() if v == "CrRendererMain"}
    stages: dict[str, float] = {}
    scripts: dict[str, float] = {}
    for e in events:
        if e.get("ph") != "X" or not isinstance(e.get("dur"), int | float):
            continue
        key = (e.get("pid"), e.get("tid"))
        ms = e["dur"] / 1000.0
        if e.get("name") in ("ThreadControllerImpl::RunTask", "RunTask"):
            by_thread[names.get(key) or "?"] = by_thread.get(names.get(key) or "?", 0.0) + ms
        if key not in main_tids:
            continue
        n = e.get("name")
        if n in ("UpdateLayoutTree", "Layout", "Paint", "PrePaint", "Layerize",
                 "UpdateLayer", "Commit", "HitTest", "ParseHTML", "MajorGC", "MinorGC",
                 "V8.GC_SCAVENGER", "V8.GCFinalizeMC", "EventDispatch", "TimerFire",
                 "FireAnimationFrame", "v8.run", "WebGL", "GPUTask"):
            stages[n] = stages.get(n, 0.0) + ms
        if n == "FunctionCall":
            url = str(((e.get("args") or {}).get("data") or {}).get("url", ""))
            where = ("viser" if "/viser/" in url else "console" if "/app/" in url
                     or "/node_modules/" in url or "/vendor/" in url else url[-40:] or "?")
            scripts[where] = scripts.get(where, 0.0) + ms
    per_s = max(seconds, 1e-9)
    rnd = lambda d: {k: round(v / per_s, 1) for k, v in  # noqa: E731
                     sorted(d.items(), key=lambda kv: -kv[1])[:12]}
    return {"unit": "ms of thread time per s of wall time", "seconds": round(seconds, 1),
            "tasks_by_thread": rnd(by_thread), "main_thread_stages": rnd(stages),
            "main_thread_script_by_source": rnd(scripts)}


def _py_spy(pid: int, seconds: float, out: Path) -> subprocess.Popen | None:
    """Sample the server with py-spy (when installed) for ``seconds`` into ``out``."""
    exe = Path(sys.executable).with_name("py-spy")
    if not exe.exists():
        return None
    return subprocess.Popen([str(exe), "record", "--nonblocking", "--format", "raw",
                             "-d", str(int(seconds)), "-r", "50", "-o", str(out),
                             "--pid", str(pid)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _py_spy_summary(out: Path) -> dict[str, Any] | None:
    """Share of the server's samples by innermost project/library frame ("collapsed")."""
    if not out.exists():
        return None
    own: dict[str, int] = {}
    roots: dict[str, int] = {}  # the thread's entry (event loop, node reader, db writer)
    total = 0
    for line in out.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not n.isdigit():
            continue
        total += int(n)
        frames = stack.split(";")
        # py-spy names files relative to sys.path: "(server/crud.py:403)"
        pick = next((f for f in reversed(frames) if "(server/" in f or "(encbilat/" in f
                     or "(viser/" in f), frames[-1])
        where = next((f for f in frames[3:6] if "(server/" in f or "(viser/" in f
                      or "(uvicorn/" in f), frames[min(3, len(frames) - 1)])
        roots[where] = roots.get(where, 0) + int(n)
        own[pick] = own.get(pick, 0) + int(n)
    top = sorted(own.items(), key=lambda kv: -kv[1])[:12]
    top_roots = sorted(roots.items(), key=lambda kv: -kv[1])[:8]
    return {"samples": total, "unit": "share of the server's non-idle samples",
            "by_thread_entry": {k[-90:]: round(v / max(total, 1), 3) for k, v in top_roots},
            "top_frames_share": {k[-90:]: round(v / max(total, 1), 3) for k, v in top}}


def _click_session(srv: Server, page: Any, args: argparse.Namespace, clicks: int
                   ) -> dict[str, Any]:
    """``clicks`` clicks on the chooser, measured in the page (:data:`_CLICK_PROBE`)."""
    from playwright.sync_api import TimeoutError as PwTimeout

    page.evaluate(_CLICK_PROBE, _CHOOSER)
    summary = page.locator(f"{_CHOOSER} summary")

    def where() -> tuple[float, float]:
        # measured before every click: the layout moves while the scene and plots load
        box = summary.bounding_box()
        assert box is not None, "the signal chooser is not on the page"
        return box["x"] + min(20.0, box["width"] / 2), box["y"] + box["height"] / 2

    lost = 0
    t0 = time.monotonic()
    for n in range(1, clicks + 1):
        x, y = where()
        page.mouse.click(x, y)
        try:
            page.wait_for_function(f"window.__clickLat.length >= {n - lost}",
                                   timeout=30_000, polling=50)
        except PwTimeout:
            lost += 1  # no visible response within 30 s
        time.sleep(0.15)  # a user's pace, not a flood
    if clicks % 2:
        page.mouse.click(*where())  # leave the chooser closed
    wall = time.monotonic() - t0
    r = page.evaluate("({lat: window.__clickLat, seen: window.__clicks, "
                      "delay: window.__inputDelay, et: window.__eventTiming, "
                      "lt: window.__longTasks, api: window.__apiRtt, "
                      "span: performance.now() - window.__probeStart})")
    lt_by: dict[str, float] = {}
    for t in r["lt"]:
        where = "scene" if "viser" in str(t["frame"]) else "console"
        lt_by[where] = lt_by.get(where, 0.0) + float(t["ms"])
    span_s = max(float(r["span"]) / 1000.0, 1e-9)
    et = r["et"]
    return {
        "clicks_sent": clicks, "clicks_seen_by_page": int(r["seen"]),
        "clicks_measured": len(r["lat"]), "clicks_without_response": lost,
        "seconds": round(wall, 1),
        "click_latency_ms": _pct(r["lat"]),
        "breakdown_ms": {
            "input_delay": _pct(r["delay"]),
            "event_timing_input_delay": _pct([e["input_delay"] for e in et]),
            "event_timing_processing": _pct([e["processing"] for e in et]),
            "event_timing_presentation": _pct([e["presentation"] for e in et]),
            "api_round_trip": _pct(r["api"]),
        },
        "long_tasks": {"n": len(r["lt"]),
                       "ms_per_s": {k: round(v / span_s, 1) for k, v in lt_by.items()},
                       "longest_ms": round(max((float(t["ms"]) for t in r["lt"]),
                                               default=0.0), 1)},
    }


def _click_latency(srv: Server, args: argparse.Namespace) -> dict[str, Any]:
    """Clicks on the Live page while a real-time trial runs (one browser, 3D scene on).

    The trial runs until every click is done (then it is stopped), so every click
    happens with the trial running. Clicks go through the browser's input pipeline
    (``page.mouse.click`` at the chooser's position, no Playwright actionability wait);
    their latency is measured in the page (see :data:`_CLICK_PROBE`). With
    ``--profile`` the clicks are repeated with the scene and the plots on and off, a
    Chrome trace of the main view is summarized and the server is sampled by py-spy.
    """
    from playwright.sync_api import sync_playwright

    scene_state: dict[str, Any] | None = None
    profile: dict[str, Any] = {}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
            page.set_default_timeout(120_000)
            page.goto(srv.url + "/#/live")
            page.fill("#login-token", srv.token)
            page.click("#login-form button[type=submit]")
            page.wait_for_selector(f"{_CHOOSER} summary")
            _set_view(page, scene=True, plots=True)  # measured as users have it
            # long enough for every click; stopped once they are done
            long = argparse.Namespace(**{**vars(args),
                                         "duration": max(args.duration, 600.0)})
            run_id, _ = _run_trial(srv, long)  # after the page is up: it sees the trial
            page.wait_for_function("Number(document.querySelector('#live-plots')"
                                   ".dataset.samples) > 10")
            spy = None
            with tempfile.TemporaryDirectory(prefix="encbilat-console-prof-") as tmp:
                trace = Path(tmp) / "trace.json"
                if args.profile:
                    spy = _py_spy(srv.proc.pid, 3600, Path(tmp) / "spy.txt")
                    browser.start_tracing(page=page, path=str(trace), screenshots=False,
                                          categories=["devtools.timeline", "v8.execute",
                                                      "blink", "gpu", "cc",
                                                      "toplevel", "disabled-by-default-"
                                                      "devtools.timeline"])
                t0 = time.monotonic()
                main = _click_session(srv, page, args, args.clicks)
                traced_s = time.monotonic() - t0  # writing the trace out is not counted
                if args.profile:
                    browser.stop_tracing()
                    profile["trace_scene_on_plots_on"] = _trace_summary(trace, traced_s)
                    print(json.dumps({"scene_on_plots_on": main, "trace": profile[
                        "trace_scene_on_plots_on"]}), file=sys.stderr, flush=True)
                    for scene, plots in ((False, True), (False, False), (True, False)):
                        page.evaluate("() => { for (const k of Object.keys(localStorage)) "
                                      "if (k.startsWith('encbilat.signals.')) "
                                      "localStorage.removeItem(k); }")
                        page.reload()
                        page.wait_for_selector(f"{_CHOOSER} summary")
                        _set_view(page, scene=scene, plots=plots)
                        time.sleep(2.0)
                        name = f"scene_{'on' if scene else 'off'}_plots_{'on' if plots else 'off'}"
                        profile[name] = _click_session(srv, page, args,
                                                       max(10, args.clicks // 2))
                        # as it comes: a long profile cut short still says something
                        print(json.dumps({name: profile[name]}), file=sys.stderr, flush=True)
                    if spy is not None:
                        spy.send_signal(2)  # SIGINT: py-spy writes what it has
                        with contextlib.suppress(subprocess.TimeoutExpired):
                            spy.wait(30)
                        profile["server_py_spy"] = _py_spy_summary(Path(tmp) / "spy.txt")
            with contextlib.suppress(httpx.HTTPError, RuntimeError):
                scene_state = srv.api("GET", "/scene")["rate"]
        finally:
            browser.close()
    running = srv.api("GET", f"/runs/{run_id}").get("status") == "running"
    t = time.perf_counter()
    with contextlib.suppress(httpx.HTTPError, RuntimeError):
        srv.api("GET", "/scene")
    outside = (time.perf_counter() - t) * 1e3
    run = _stop_run(srv, run_id, 300.0)
    out = {"visible_response": VISIBLE_RESPONSE,
           "run_id": run_id, "status": run.get("status"),
           "trial_running_throughout": running, **main,
           "miss_rate": _miss_rate(run), "scene_rate": scene_state,
           "api_round_trip_outside_browser_ms": round(outside, 1)}
    if profile:
        out["profile"] = {"scene_on_plots_on": {k: main[k] for k in
                                                ("click_latency_ms", "breakdown_ms",
                                                 "long_tasks")}, **profile}
    return out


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
    p.add_argument("--profile", action="store_true", help="also profile the click phase: "
                   "scene/plots on vs off, a Chrome trace summary, py-spy on the server")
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
