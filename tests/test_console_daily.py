"""The console a lab uses every day, in headless Chromium against a real lab server.

One real ``encbilat serve`` (real batch trials and real-time node processes) for the
module. Checked here (issue 13): the tokens page; role-aware controls (a viewer sees
operator controls disabled with the reason); readable plots (height, ticks, units,
"time [s]"), hover readouts and the per-user signal chooser; server-side sort across
pages; progress with elapsed/remaining time for batch and real-time trials; the E-STOP,
blocked-start and resume texts; node pills cleared at the end. Every page is saved to
``test-artifacts/``.
"""

from __future__ import annotations

import re
from typing import Any

import browser_helpers as bh
import pytest

from encbilat.labproc import wait_until

pytestmark = pytest.mark.browser
browser, lab = bh.browser, bh.lab
shot = bh.shot

T = 60_000  # ms: the machine is shared; waits are for conditions, never fixed sleeps
STATE: dict[str, Any] = {}
# The 3D scene is off for these users (it is not under test here and costs CPU).
SCENE_OFF = """for (const n of ['bootstrap-admin', 'daily-viewer', 'daily-operator'])
  localStorage.setItem('encbilat.scene.' + n, 'off');"""


api = bh.api


def new_page(browser: Any, lab: Any, token: str | None = None, hash_: str = "#/live") -> Any:
    return bh.logged_in_page(browser, lab, token, hash_, init_script=SCENE_OFF, timeout_ms=T)


@pytest.fixture(scope="module")
def admin(browser: Any, lab: Any) -> Any:
    pg = new_page(browser, lab)
    yield pg
    assert not pg.errors, pg.errors
    pg.context.close()


def test_tokens_page_create_copy_list_revoke(admin: Any, lab: Any) -> None:
    pg = admin
    pg.click("#nav a[data-page=tokens]")
    pg.wait_for_selector("#tokens-table")
    tokens = {}
    for name, role in (("daily-viewer", "viewer"), ("daily-operator", "operator"),
                       ("revoke-me", "viewer")):
        pg.fill("#token-form input[name=name]", name)
        pg.select_option("#token-form select[name=role]", role)
        pg.click("#token-create")
        pg.wait_for_selector(f"#token-created:has-text('{name}')")
        secret = pg.inner_text("#token-secret").strip()
        assert secret.startswith("ebt_") and pg.locator("#token-copy").is_visible()
        tokens[name] = secret
        pg.wait_for_selector(f"#tokens-table td:text-is('{name}')")
    shot(pg, "daily-01-token-created")
    # the secret is shown once: the list never has it
    assert not any(t in pg.inner_text("#tokens-table") for t in tokens.values())
    with api(lab, tokens["daily-viewer"]) as c:
        assert c.get("/auth/me").json()["role"] == "viewer"
    pg.click("#token-dismiss")
    assert pg.locator("#token-secret").count() == 0
    row = pg.locator("#tokens-table tr", has_text="revoke-me")
    pg.once("dialog", lambda d: d.accept())
    row.locator("button.revoke").click()
    pg.wait_for_selector("#tokens-table tr:has-text('revoke-me') .pill:has-text('revoked')")
    with api(lab, tokens["revoke-me"]) as c:
        assert c.get("/auth/me").status_code == 401
    shot(pg, "daily-02-tokens")
    STATE["tokens"] = tokens


def test_viewer_sees_operator_controls_disabled(browser: Any, lab: Any) -> None:
    pg = new_page(browser, lab, STATE["tokens"]["daily-viewer"])
    pg.wait_for_selector("#trial-form")
    pg.wait_for_selector("#rotate-leader")
    for sel in ("#estop", "#start", "#stop", "#rotate-leader", "#rotate-both"):
        el = pg.locator(sel)
        assert el.is_disabled(), sel
        assert "operator role" in (el.get_attribute("title") or ""), sel
    assert "you are viewer" in pg.get_attribute("#estop", "title")
    assert pg.locator("#trial-form select[name=scenario]").is_disabled()
    assert not pg.locator("#nav a[data-page=tokens]").is_visible()  # admin only
    shot(pg, "daily-03-viewer-live")
    pg.goto(lab.url + "/#/tokens")
    pg.wait_for_selector("#tokens-error:has-text('Only admins')")
    assert pg.locator("#token-create").is_disabled()
    assert not pg.errors, pg.errors
    pg.context.close()
    # the operator has them enabled
    pg = new_page(browser, lab, STATE["tokens"]["daily-operator"])
    pg.wait_for_selector("#trial-form")
    assert pg.locator("#estop").is_enabled() and pg.locator("#start").is_enabled()
    pg.context.close()


def test_server_side_sort_across_pages(admin: Any, lab: Any) -> None:
    amps = [4.0, 30.0, 12.0, 22.0, 8.0, 26.0, 16.0]
    with api(lab) as c:
        ids = []
        for a in amps:
            r = c.post("/runs", json={"scenario": "free-motion", "mode": "plain",
                                      "duration_s": 1.0, "tags": ["sortpage"],
                                      "overrides": {"yaw_amplitude_deg": a}})
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
        runs = [wait_until(lambda i=i: (r := c.get(f"/runs/{i}").json())["status"]
                           not in ("queued", "running") and r, 120, f"run {i}") for i in ids]
    err = {r["id"]: r["metrics"]["tracking_error_max_deg"]["yaw"] for r in runs}
    want = sorted(ids, key=lambda i: -err[i])
    STATE["sort_ids"] = ids
    pg = admin
    pg.goto(lab.url + "/#/runs?limit=3")
    pg.wait_for_selector("#runs-table tr[data-run-id]")
    pg.fill("#run-filters input[name=tag]", "sortpage")
    pg.click("#run-filters button[type=submit]")
    pg.wait_for_function("document.querySelectorAll('#runs-table tr[data-run-id]').length === 3"
                         " && document.querySelector('#runs-pager').textContent.includes('7 runs')")
    head = "#runs-table button.sort[data-sort='metrics.tracking_error_max_deg.yaw']"
    pg.click(head)  # numbers sort descending first
    seen: list[int] = []
    for page_no in range(3):
        first = want[3 * page_no]
        pg.wait_for_selector(f"#runs-table tbody tr:first-child[data-run-id='{first}']")
        seen += [int(x) for x in pg.eval_on_selector_all(
            "#runs-table tr[data-run-id]", "rs => rs.map((r) => r.dataset.runId)")]
        if page_no == 0:
            shot(pg, "daily-04-runs-sorted")
        if page_no < 2:
            pg.click("#runs-pager button:has-text('Next')")
    assert seen == want  # page 1 has the three largest of all seven, and so on
    assert pg.locator("#runs-table .pill[data-state=completed]").count() >= 1  # outcome badges


def test_run_detail_plots_readable_hover_and_chooser(admin: Any, lab: Any) -> None:
    pg = admin
    rid = STATE["sort_ids"][1]
    pg.goto(f"{lab.url}/#/runs/{rid}")
    pg.wait_for_selector("#run-plots .plot-box[data-plot=theta-yaw] .uplot")
    info = pg.evaluate("""() => [...document.querySelectorAll('#run-plots .plot-box')]
      .filter((b) => !b.hidden).map((b) => { const u = b.uplot; return {
        id: b.dataset.plot, h: u.height, y: u.axes[1].label, x: u.axes[0].label,
        ticks: (u.axes[1]._splits || []).length,
        vals: (u.axes[1]._values || []).map(String) }; })""")
    assert len(info) >= 6, info
    for p in info:
        assert p["h"] >= 220, p
        assert p["x"] == "time [s]", p
        assert re.search(r"\[.+\]$", p["y"]), p  # a unit in every y label
        assert p["ticks"] >= 4, p
        assert len(set(p["vals"])) == len(p["vals"]), p  # no "0, 0, -0"
    labels = {p["id"]: p["y"] for p in info}
    assert labels["theta-yaw"] == "θ [°]" and labels["i-yaw"] == "i [A]"
    assert labels["compute_ms"] == "compute [ms]"
    # hover: the legend shows every series' value at the cursor
    box = pg.locator("#run-plots .plot-box[data-plot=theta-yaw] .u-over")
    bb = box.bounding_box()
    pg.mouse.move(bb["x"] + bb["width"] * 0.6, bb["y"] + bb["height"] / 2)
    pg.wait_for_function("""() => { const u = document.querySelector(
        '#run-plots .plot-box[data-plot=theta-yaw]').uplot; return u.cursor.idx != null; }""")
    hover = pg.evaluate("""async () => {
      const { readout } = await import('/app/plots.js');
      const b = document.querySelector('#run-plots .plot-box[data-plot=theta-yaw]');
      const u = b.uplot, i = u.cursor.idx;
      const shown = [...b.querySelectorAll('.u-legend .u-series')].map(
        (s) => s.querySelector('.u-value').textContent);
      return { shown, want: u.data.slice(1).map((a) => readout(a[i])), t: u.data[0][i] };
    }""")
    assert len(hover["shown"]) == 3  # time, leader, follower
    assert hover["shown"][1:] == hover["want"] and "—" not in hover["want"], hover
    shot(pg, "daily-05-run-hover")
    # the chooser hides a plot; the choice is remembered for this user after a reload
    pg.click("#run-chooser summary")
    pg.uncheck("#run-chooser input[data-group=theta-pitch]")
    assert pg.locator("#run-plots .plot-box[data-plot=theta-pitch]").is_hidden()
    pg.check("#run-chooser input[data-group=omega-yaw]")  # off by default
    pg.wait_for_selector("#run-plots .plot-box[data-plot=omega-yaw]:not([hidden])")
    pg.reload()
    pg.wait_for_selector("#run-plots .plot-box[data-plot=theta-yaw] .uplot")
    assert pg.locator("#run-plots .plot-box[data-plot=theta-pitch]").is_hidden()
    assert pg.locator("#run-plots .plot-box[data-plot=omega-yaw]").is_visible()
    # resizable: dragging the grip makes the plot taller
    grip = pg.locator("#run-plots .plot-box[data-plot=theta-yaw] .plot-resize")
    g = grip.bounding_box()
    pg.mouse.move(g["x"] + 20, g["y"] + g["height"] / 2)
    pg.mouse.down()
    pg.mouse.move(g["x"] + 20, g["y"] + 120, steps=5)
    pg.mouse.up()
    hgt = pg.evaluate("document.querySelector('#run-plots [data-plot=theta-yaw]').uplot.height")
    assert hgt >= 330, hgt
    shot(pg, "daily-06-run-chooser")
    # another user keeps the defaults
    other = new_page(browser_of(pg), lab, STATE["tokens"]["daily-viewer"], f"#/runs/{rid}")
    other.wait_for_selector("#run-plots .plot-box[data-plot=theta-yaw] .uplot")
    assert other.locator("#run-plots .plot-box[data-plot=theta-pitch]").is_visible()
    assert other.locator("#run-plots .plot-box[data-plot=omega-yaw]").is_hidden()
    other.context.close()


def browser_of(pg: Any) -> Any:
    return pg.context.browser


def test_batch_progress_shows_elapsed_and_remaining(admin: Any, lab: Any) -> None:
    pg = admin
    pg.goto(lab.url + "/#/live")
    pg.wait_for_selector("#trial-form")
    pg.select_option("#trial-form select[name=kind]", "batch")
    pg.select_option("#trial-form select[name=mode]", "encrypted")
    pg.select_option("#trial-form select[name=group]", "safe-128")
    pg.fill("#trial-form input[name=duration_s]", "6")
    pg.click("#start")
    pg.wait_for_function("""() => { const p = document.querySelector('#run-progress');
        return p && Number(p.dataset.progress) > 0.05 && Number(p.dataset.progress) < 0.95
          && /remaining \\d+:\\d\\d/.test(p.textContent); }""")
    txt = pg.inner_text("#progress-times")
    assert re.search(r"elapsed \d+:\d\d · remaining \d+:\d\d · 6 s trial", txt), txt
    shot(pg, "daily-07-batch-progress")
    pg.wait_for_selector("#progress-times:has-text('ended · completed')", timeout=180_000)
    assert pg.get_attribute("#run-progress", "data-progress") == "1.0000"


def test_realtime_progress_estop_resume_texts(admin: Any, lab: Any) -> None:
    pg = admin
    if "#/live" not in pg.url:
        pg.goto(lab.url + "/#/live")
    pg.wait_for_selector("#trial-form")
    pg.select_option("#trial-form select[name=kind]", "realtime")
    pg.select_option("#trial-form select[name=mode]", "plain")
    pg.fill("#trial-form input[name=duration_s]", "40")
    before = pg.evaluate("document.querySelector('#active-run a')?.getAttribute('href') ?? null")
    pg.click("#start")
    pg.wait_for_function("""(before) => { const p = document.querySelector('#run-progress');
        const a = document.querySelector('#active-run a');
        return a && a.getAttribute('href') !== before && p
          && Number(p.dataset.progress) > 0.02 && Number(p.dataset.progress) < 0.9; }""",
                         arg=before)
    rid = int(pg.locator("#active-run a").first.get_attribute("href").rsplit("/", 1)[1])
    assert re.search(r"elapsed \d+:\d\d of 0:40 · remaining 0:\d\d",
                     pg.inner_text("#progress-times"))
    pg.wait_for_selector("#node-states:not([hidden])")
    # live plots: labelled from the column table, hover readout on the live plot too
    pg.wait_for_selector("#live-plots .plot-box[data-plot=theta-yaw] .uplot")
    assert pg.evaluate("document.querySelector('#live-plots [data-plot=theta-yaw]')"
                       ".uplot.axes[0].label") == "time [s]"
    shot(pg, "daily-08-live-realtime")
    # E-STOP: the toast names the trial and the state
    pg.click("#estop")
    pg.wait_for_selector(f"#toast:has-text('trial {rid} e-stopped: currents zero; "
                         "resume or stop')")
    pg.wait_for_selector("#resume:has-text('Resume from e-stop')")
    assert "45 °/s" in pg.inner_text("#resume-hint")
    shot(pg, "daily-09-estop")
    # a start during the e-stop explains itself in console terms
    pg.select_option("#trial-form select[name=kind]", "batch")
    pg.click("#start")
    pg.wait_for_selector("#toast:has-text('Cannot start: the lab is in e-stop')")
    assert "POST" not in pg.inner_text("#toast")
    pg.click("#resume")
    pg.wait_for_selector("#toast:has-text('resumed from e-stop')")
    assert f"trial {rid} re-synchronizes the follower" in pg.inner_text("#toast")
    pg.wait_for_selector("#safety-pill[data-state=normal]")
    with api(lab) as c:
        wait_until(lambda: any(e["kind"] == "resynced" for e in
                               c.get(f"/runs/{rid}").json().get("events", [])), 60,
                   "the follower's re-synchronization event")
        assert c.post(f"/runs/{rid}/stop").status_code == 200
    # the run ends: its outcome shows, the node pills go
    pg.wait_for_selector("#progress-times:has-text('ended')")
    pg.wait_for_selector("#node-states", state="hidden")
    shot(pg, "daily-10-realtime-ended")


def test_estop_when_idle_says_so(admin: Any, lab: Any) -> None:
    pg = admin
    pg.click("#estop")
    pg.wait_for_selector("#toast:has-text('no trial was running')")
    assert "every trial stopped" not in pg.inner_text("#toast")
    pg.wait_for_selector("#resume")
    pg.click("#resume")
    pg.wait_for_selector("#safety-pill[data-state=normal]")


def test_screenshots_of_every_page(admin: Any, lab: Any) -> None:
    pg = admin
    ids = STATE["sort_ids"]
    for name, hash_, sel in (
            ("live", "#/live", "#trial-form"), ("runs", "#/runs", "#runs-table tr[data-run-id]"),
            ("run", f"#/runs/{ids[0]}", "#run-plots .uplot"),
            ("compare", f"#/compare?ids={ids[0]},{ids[1]}", "#compare-plots .uplot"),
            ("keys", "#/keys", "#main"), ("models", "#/models", "#models-list"),
            ("tokens", "#/tokens", "#tokens-table")):
        pg.goto(lab.url + "/" + hash_)
        pg.wait_for_selector(sel)
        if name == "compare":
            labels = pg.evaluate("[...document.querySelectorAll('#compare-plots .plot-box')]"
                                 ".map((b) => b.uplot.axes[1].label)")
            assert labels and all(re.search(r"\[.+\]$", x) for x in labels), labels
        shot(pg, f"daily-page-{name}")
