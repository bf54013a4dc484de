"""The Live page stays responsive (issue 13, item 9), in headless Chromium against a real
lab server: live messages only mark the plots dirty and one redraw pass shows any number
of them (never a redraw per message); a click that waits for the server shows that it
was taken at once (a pending state) and the confirmed state after the server answered.
No timing is asserted: what is checked is what the page shows and how often it drew.
"""

from __future__ import annotations

import itertools
from typing import Any

import browser_helpers as bh
import pytest

pytestmark = pytest.mark.browser
browser, lab = bh.browser, bh.lab

T = 60_000  # ms: waits are for conditions, never fixed sleeps
SCENE_OFF = "localStorage.setItem('encbilat.scene.bootstrap-admin', 'off');"


@pytest.fixture(scope="module")
def page(browser: Any, lab: Any) -> Any:
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    ctx.add_init_script(SCENE_OFF)
    pg = ctx.new_page()
    pg.set_default_timeout(T)
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    bh.login(pg, lab, None, "#/live", timeout_ms=None)
    pg.wait_for_selector("#live-chooser summary")
    yield pg
    assert not errors, errors
    ctx.close()


# Ten live messages of a (made-up) real-time run in ONE task, as a burst of WebSocket
# messages that arrive while the main thread is busy would be handed over.
BURST = """async ([k0, n]) => {
  const feed = await import('/app/feed.js');
  for (let k = k0; k < k0 + n; k++) {
    feed.dispatch({ safety: 'normal', batch: {}, server_time: Date.now() / 1000,
      active: { run_id: 987654, kind: 'realtime', t: k * 0.01, step: k,
                theta_l_yaw: Math.sin(k / 5), theta_f_yaw: Math.sin(k / 5) - 0.01,
                tau_l_yaw: 0.01 * k, tau_f_yaw: -0.01 * k } });
  }
}"""
SETTLED = """(n) => { const p = document.querySelector('#live-plots');
  return Number(p.dataset.samples) === n && Number(p.dataset.redraws) > 0; }"""
TWO_FRAMES = "() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))"


def test_live_plots_coalesce_messages_into_one_redraw(page: Any) -> None:
    page.evaluate(BURST, [0, 10])
    page.wait_for_function(SETTLED, arg=10)
    page.evaluate(TWO_FRAMES)
    first = int(page.evaluate("document.querySelector('#live-plots').dataset.redraws"))
    yaw = "document.querySelector('#live-plots [data-plot=theta-yaw]').uplot"
    assert page.evaluate(f"{yaw}.data[0].length") == 10
    # the next ten messages, again in one task: every sample kept, ONE more redraw
    page.evaluate(BURST, [10, 10])
    page.wait_for_function(SETTLED, arg=20)
    for _ in range(3):
        page.evaluate(TWO_FRAMES)
    assert int(page.evaluate("document.querySelector('#live-plots').dataset.redraws")) \
        == first + 1
    data = page.evaluate(f"{yaw}.data")
    assert data[0] == pytest.approx([k * 0.01 for k in range(20)])
    assert len(data) == 3 and all(v is not None for v in data[1])
    # the run box shows the newest message of the burst (coalesced, not skipped)
    page.wait_for_selector("#active-run a[href='#/runs/987654']")
    bh.shot(page, "responsive-01-coalesced")


# Records every state of the buttons under a root: [pending?, text] per mutation.
RECORD = """(sel) => { window.__seen = [];
  const root = document.querySelector(sel);
  const note = () => { for (const b of root.querySelectorAll('button'))
    window.__seen.push([b.id, b.dataset.pending === 'true', b.getAttribute('aria-busy'),
                        b.textContent.trim()]); };
  new MutationObserver(note).observe(root, { attributes: true, childList: true,
                                             subtree: true, characterData: true });
}"""


def test_estop_and_resume_show_pending_then_the_confirmed_state(page: Any) -> None:
    page.evaluate(RECORD, "body")
    page.click("#estop")
    page.wait_for_selector("#toast:has-text('E-STOP engaged: no trial was running')")
    page.wait_for_selector("#resume:has-text('Resume from e-stop')")
    seen = page.evaluate("window.__seen")
    assert ["estop", True, "true", "E-STOP…"] in seen  # the click was taken at once
    # ... and resolved: the button is itself again, not pending
    assert page.evaluate("""(() => { const b = document.getElementById('estop');
      return [b.dataset.pending ?? null, b.getAttribute('aria-busy'), b.disabled]; })()""") \
        == [None, None, False]
    assert "E-STOP…" not in page.inner_text("#estop")
    page.evaluate(RECORD, "body")
    page.click("#resume")
    page.wait_for_selector("#toast:has-text('resumed from e-stop')")
    seen = page.evaluate("window.__seen")
    assert ["resume", True, "true", "Resuming…"] in seen
    page.wait_for_selector("#safety-box:has-text('Normal operation')")
    assert page.locator("#resume").count() == 0
    bh.shot(page, "responsive-02-resumed")


def test_scene_frames_are_capped_and_held_during_input(page: Any) -> None:
    # capFrames paces a window's animation loop (the scene iframe's on the Live page):
    # no frame before the hold ends, then at most one per interval; nothing is lost
    out = page.evaluate("""async () => {
      const { capFrames } = await import('/app/frames.js');
      const win = { requestAnimationFrame: (cb) => window.requestAnimationFrame(cb),
                    cancelAnimationFrame: (id) => window.cancelAnimationFrame(id) };
      const hold = performance.now() + 200;
      const stats = capFrames(win, { minIntervalMs: () => 50, holdUntil: () => hold });
      const times = [];
      await new Promise((done) => {
        const loop = () => { times.push(performance.now());
          if (times.length < 6) win.requestAnimationFrame(loop); else done(); };
        win.requestAnimationFrame(loop);
      });
      let cancelled = true;
      const id = win.requestAnimationFrame(() => { cancelled = false; });
      win.cancelAnimationFrame(id);
      await new Promise((r) => setTimeout(r, 300));
      return { hold, times, cancelled, stats: { ...stats } };
    }""")
    times = out["times"]
    assert len(times) == 6 and times[0] >= out["hold"]
    # never closer than the interval (a timer may fire a fraction of a ms early)
    assert all(b - a >= 45 for a, b in itertools.pairwise(times))
    assert out["cancelled"] and out["stats"]["frames"] == 6 and out["stats"]["deferred"] >= 6
    assert out["stats"]["held"] >= 1  # the first frame waited for the hold


def test_live_scene_iframe_is_paced(browser: Any, lab: Any) -> None:
    # with the scene on, the Live page paces the /viser/ iframe's frames (this headless
    # browser draws WebGL in software: capped) and holds them during a click
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    ctx.add_init_script("localStorage.setItem('encbilat.scene.bootstrap-admin', 'on');")
    pg = ctx.new_page()
    pg.set_default_timeout(T)
    try:
        bh.login(pg, lab, None, "#/live", timeout_ms=None)
        pg.wait_for_function("document.getElementById('scene')?.frameStats?.frames > 0")
        soft = pg.evaluate("(async () => (await import('/app/live.js')).softwareWebGL())()")
        assert pg.get_attribute("#scene", "data-max-fps") == ("15" if soft else "")
        # a press in the console holds the scene's next frame (requested in the same task)
        held = pg.evaluate("""() => { const s = document.getElementById('scene');
          const before = s.frameStats.held;
          document.querySelector('#live-chooser summary').dispatchEvent(
            new PointerEvent('pointerdown', { bubbles: true }));
          const deferred = s.frameStats.deferred;
          s.contentWindow.requestAnimationFrame(() => {});
          return [before, s.frameStats.held, s.frameStats.deferred - deferred]; }""")
        # the new request waits, and so do frames the scene had requested before (hold())
        assert held[2] == 1 and held[1] >= held[0] + 1
    finally:
        ctx.close()


def test_scene_frame_already_requested_is_taken_back_on_input(page: Any) -> None:
    # a frame the scene requested before the click (already with the browser) is held too
    out = page.evaluate("""async () => {
      const { capFrames } = await import('/app/frames.js');
      const win = { requestAnimationFrame: (cb) => window.requestAnimationFrame(cb),
                    cancelAnimationFrame: (id) => window.cancelAnimationFrame(id) };
      let hold = 0;
      const stats = capFrames(win, { minIntervalMs: () => 0, holdUntil: () => hold });
      let ran = null, done;
      const fired = new Promise((r) => { done = r; });
      win.requestAnimationFrame(() => { ran = performance.now(); done(); });  // not deferred
      const deferredBefore = stats.deferred;
      hold = performance.now() + 200;  // then the user clicks
      stats.hold();
      await fired;
      return { deferredBefore, hold, ran, held: stats.held, frames: stats.frames };
    }""")
    assert out["deferredBefore"] == 0 and out["held"] == 1 and out["frames"] == 1
    assert out["ran"] is not None and out["ran"] >= out["hold"]
