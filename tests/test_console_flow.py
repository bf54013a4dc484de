"""The operator console in headless Chromium against a real lab server on 127.0.0.1.

One server for the module (:func:`browser_helpers.lab`), one browser for the session.
The tests run in order and share one logged-in page: log in, start a free-motion trial,
watch the 3D scene and the live plots, rotate keys, E-STOP, find the run in the list,
open its detail page, download the visible window as CSV, compare two runs. Every test
saves a screenshot to ``test-artifacts/``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any

import browser_helpers as bh
import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from encbilat.labproc import wait_until
from server.export import csv_header

pytestmark = pytest.mark.browser
browser, lab = bh.browser, bh.lab  # fixtures: one browser per session, one server per module
login, shot = bh.login, bh.shot

T = 20_000  # ms, generous wait for selectors and conditions
START_T = 120_000  # ms, a real-time start: two node processes spawned and built
STATE: dict[str, Any] = {}


def api(lab: Any) -> httpx.Client:
    return httpx.Client(base_url=lab.url + "/api/v1", timeout=30.0,
                        headers={"Authorization": f"Bearer {lab.token}"})


# Every uPlot in a container has data and finite scales (i.e. it really drew something).
PLOTS_DRAWN = """(sel) => {
  const boxes = [...document.querySelectorAll(sel + ' .plot-box')];
  return boxes.length > 0 && boxes.every((b) => b.uplot && b.uplot.data[0].length > 5
    && Number.isFinite(b.uplot.scales.x.min) && Number.isFinite(b.uplot.scales.x.max)
    && b.uplot.data.slice(1).some((y) => y.some((v) => v != null)));
}"""


PLOTS_DIAG = """(sel) => [...document.querySelectorAll(sel + ' .plot-box')].map((b) => {
  const u = b.uplot;
  return [b.dataset.plot, u && u.scales.x.min, u && u.scales.x.max,
          u && u.data.map((a) => a.filter((v) => v != null).length)];
})"""


def wait_plots(page: Any, sel: str) -> None:
    """Wait until every plot under ``sel`` drew data; say which did not otherwise."""
    try:
        page.wait_for_function(PLOTS_DRAWN, arg=sel, timeout=T)
    except Exception as exc:
        diag = page.evaluate(PLOTS_DIAG, sel)
        raise AssertionError(f"plots under {sel} did not all draw data: {diag}") from exc


@pytest.fixture(scope="module")
def page(browser: Any, lab: Any) -> Any:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    pg = ctx.new_page()
    pg.set_default_timeout(T)
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    STATE["page_errors"] = errors
    # Viser's frames arrive over the /viser websocket of the scene's iframe.
    poses: list[tuple[float, ...]] = []
    STATE["leader_yaw_poses"] = poses
    STATE["viser_ws"] = []

    def on_message(m: dict[str, Any]) -> None:
        if m.get("type") == "SetOrientationMessage" and m.get("name") == "/arms/leader/yaw":
            poses.append(tuple(round(float(x), 6) for x in m["wxyz"]))

    bh.on_viser_messages(pg, on_message, on_connect=STATE["viser_ws"].append)
    yield pg
    ctx.close()


def test_without_login_everything_refuses(browser: Any, lab: Any) -> None:
    with httpx.Client(base_url=lab.url, timeout=10.0) as c:
        assert c.get("/api/v1/runs").status_code == 401
        assert c.get("/api/v1/auth/me").status_code == 401
        assert c.post("/api/v1/safety/estop").status_code == 401
        assert c.get("/viser/").status_code in (401, 403)
    ws_url = lab.url.replace("http", "ws")
    for path in ("/api/v1/live", "/viser"):
        # the handshake is refused (close before accept -> HTTP 403)
        with pytest.raises(InvalidStatus) as exc:
            with connect(ws_url + path, open_timeout=5):
                pass
        assert exc.value.response.status_code in (401, 403), path
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = ctx.new_page()
    pg.goto(lab.url + "/#/runs")
    pg.wait_for_selector("#login-form", timeout=T)
    assert pg.locator("#runs-table").count() == 0
    # a wrong token is refused with the server's message
    pg.fill("#login-token", "ebt_" + "x" * 43)
    pg.click("#login-form button[type=submit]")
    pg.wait_for_selector("#login-error:has-text('invalid')", timeout=T)
    shot(pg, "console-01-login-refused")
    ctx.close()


def test_login_shows_live_page(page: Any, lab: Any) -> None:
    login(page, lab)
    page.wait_for_selector("#trial-form")
    page.wait_for_selector("#safety-pill[data-state='normal']")
    assert page.locator("#estop").is_visible()
    assert page.locator("#nav a.active").inner_text() == "Live"
    # the scenario list comes from the server
    page.wait_for_selector("#trial-form select[name=scenario] option[value='free-motion']",
                           state="attached")
    shot(page, "console-02-live-idle")


def test_start_free_motion_trial_live_plot_and_scene(page: Any, lab: Any) -> None:
    # the console pauses the 3D scene where WebGL runs in software (as in this headless
    # browser): turn it on first, as a user would, so it loads while the trial starts
    paused = page.inner_text("#scene-toggle") == "Show 3D"
    if paused:
        page.click("#scene-toggle")
    page.select_option("#trial-form select[name=scenario]", "free-motion")
    page.select_option("#trial-form select[name=kind]", "realtime")
    page.select_option("#trial-form select[name=mode]", "encrypted")
    page.select_option("#trial-form select[name=group]", "safe-128")
    assert page.locator("#group-warning").is_visible()  # insecure group is marked
    page.fill("#trial-form input[name=duration_s]", "60")
    page.click("#start")
    # the start answers once both node processes are built (they take commands then):
    # seconds here, far longer while other suites load this shared machine
    page.wait_for_selector("#active-run a[href^='#/runs/']", timeout=START_T)
    run_id = int(page.locator("#active-run a").first.get_attribute("href").rsplit("/", 1)[1])
    STATE["rt_run"] = run_id
    # live plots: the ring buffers fill from the WebSocket and the plots redraw
    page.wait_for_function(
        "Number(document.querySelector('#live-plots').dataset.samples) > 30", timeout=T)
    wait_plots(page, "#live-plots")
    with api(lab) as c:
        assert c.get(f"/runs/{run_id}").json()["status"] == "running"
    # the 3D scene connects through /viser/ and the leader's pose changes over time
    wait_until(lambda: STATE["viser_ws"], 30, "the scene iframe's websocket to /viser")
    wait_until(lambda: len(set(STATE["leader_yaw_poses"])) >= 5, 30,
               "changing leader yaw poses from the scene")
    if paused:
        page.click("#scene-toggle")  # paused again for the rest of the flow
    assert not STATE["page_errors"], STATE["page_errors"]
    shot(page, "console-03-live-running")


def test_rotate_keys_changes_epoch(page: Any, lab: Any) -> None:
    cell = page.locator("#keys-table tr[data-node=leader] td[data-field=epoch]")
    wait_until(lambda: cell.inner_text().strip().isdigit(), 20, "a leader key epoch")
    before_l = int(cell.inner_text())
    fcell = page.locator("#keys-table tr[data-node=follower] td[data-field=epoch]")
    before_f = int(fcell.inner_text())
    page.click("#rotate-both")
    wait_until(lambda: cell.inner_text().strip() == str(before_l + 1), 20,
               "the leader epoch to increase")
    wait_until(lambda: fcell.inner_text().strip() == str(before_f + 1), 20,
               "the follower epoch to increase")
    with api(lab) as c:
        nodes = {k["node"]: k for k in c.get("/keys").json()["nodes"]}
    assert nodes["leader"]["epoch"] == before_l + 1
    fp = page.locator("#keys-table tr[data-node=leader] td[data-field=fingerprint]")
    assert fp.get_attribute("title") == nodes["leader"]["fingerprint"]
    page.click("#rotate-leader")
    wait_until(lambda: cell.inner_text().strip() == str(before_l + 2), 20, "leader-only rotation")
    assert fcell.inner_text().strip() == str(before_f + 1)
    shot(page, "console-04-keys-rotated")


def test_estop_shows_safe_state_and_resume(page: Any, lab: Any) -> None:
    run_id = STATE["rt_run"]
    page.click("#estop")
    page.wait_for_selector("#safety-pill[data-state='estop']")
    page.wait_for_selector("#resume")
    # the followed run shows its safe state: stopped (test double) or the nodes' e-stop
    page.wait_for_selector("#active-run .pill:is([data-state=stopped], [data-state=estop],"
                           " [data-state=safe_hold], [data-state=finished])")
    with api(lab) as c:
        assert c.get("/safety").json()["safety"] == "estop"
        wait_until(lambda: c.get(f"/runs/{run_id}").json()["status"] == "stopped"
                   or (c.get("/status").json().get("active_realtime") == run_id), 30,
                   "the run to stop or hold after the e-stop")
        # new trials are refused while the e-stop holds
        r = c.post("/runs", json={"scenario": "free-motion", "mode": "plain", "duration_s": 1})
        assert r.status_code == 409
    shot(page, "console-05-estop")
    page.click("#resume")
    page.wait_for_selector("#safety-pill[data-state='normal']")
    with api(lab) as c:
        assert c.get("/safety").json()["safety"] == "normal"


def test_batch_trial_and_runs_list(page: Any, lab: Any) -> None:
    # a real lock-step free-motion trial (plain, short) from the form
    page.select_option("#trial-form select[name=kind]", "batch")
    page.select_option("#trial-form select[name=mode]", "plain")
    page.fill("#trial-form input[name=duration_s]", "4")
    page.click("#start")
    wait_until(lambda: page.locator("#active-run a").count()
               and int(page.locator("#active-run a").first.get_attribute("href")
                       .rsplit("/", 1)[1]) != STATE["rt_run"], 20, "the batch run id")
    batch_id = int(page.locator("#active-run a").first.get_attribute("href").rsplit("/", 1)[1])
    STATE["batch_run"] = batch_id
    with api(lab) as c:
        run = wait_until(lambda: (r := c.get(f"/runs/{batch_id}").json())["status"]
                         not in ("queued", "running") and r, 120, "the batch trial to end")
    assert run["status"] == "completed", run
    page.click("#nav a[data-page=runs]")
    page.wait_for_selector(f"#runs-table tr[data-run-id='{batch_id}']")
    page.wait_for_selector(f"#runs-table tr[data-run-id='{STATE['rt_run']}']")
    row = page.locator(f"#runs-table tr[data-run-id='{batch_id}']")
    assert "free-motion" in row.inner_text() and "completed" in row.inner_text()
    # filter by mode: only the plain run stays
    page.select_option("#run-filters select[name=mode]", "plain")
    page.wait_for_selector(f"#runs-table tr[data-run-id='{STATE['rt_run']}']", state="detached")
    assert page.locator(f"#runs-table tr[data-run-id='{batch_id}']").count() == 1
    page.click("#run-filters button[type=button]")  # reset
    page.wait_for_selector(f"#runs-table tr[data-run-id='{STATE['rt_run']}']")
    shot(page, "console-06-runs")


def test_run_detail_plots_and_csv_window(page: Any, lab: Any) -> None:
    run_id = STATE["batch_run"]
    page.goto(f"{lab.url}/#/runs/{run_id}")
    page.wait_for_function("Number(document.querySelector('#run-plots')?.dataset.points) > 10")
    assert page.locator("#run-plots .uplot").count() >= 6
    wait_plots(page, "#run-plots")
    assert page.locator("#run-plots [data-plot=error]").count() == 1  # derived signal
    assert page.locator("#ref-metrics").inner_text().count("±1°") == 1
    # zoom into a window by dragging on the first plot; every plot follows (linked x)
    over = page.locator("#run-plots .uplot .u-over").first
    box = over.bounding_box()
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + box["width"] * 0.3, y)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.6, y, steps=8)
    page.mouse.up()
    page.wait_for_selector("#window-info:has-text('window')")
    link = page.locator("#csv-download")
    t0, t1 = float(link.get_attribute("data-t0")), float(link.get_attribute("data-t1"))
    with api(lab) as c:
        full = c.get(f"/runs/{run_id}").json()
    assert 0 < t0 < t1 < full["duration_s"] + 1
    with page.expect_download() as dl:
        link.click()
    text = open(dl.value.path(), encoding="utf-8").read()
    with api(lab) as c:
        ref = c.get(f"/runs/{run_id}/samples", params={"format": "json", "t0": t0, "t1": t1}).json()
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == csv_header(ref["columns"])  # names with units: "t [s]", ...
    assert len(rows) - 1 == len(ref["rows"]) > 5
    for got, want in zip(rows[1:], ref["rows"]):
        for g, w in zip(got, want):
            assert (w is None and g in ("nan", "")) or math.isclose(float(g), w, rel_tol=1e-12,
                                                                    abs_tol=1e-300)
    ti = ref["columns"].index("t")
    assert t0 <= ref["rows"][0][ti] and ref["rows"][-1][ti] <= t1
    # the Parquet button gives the same window, same values (issue 15)
    import pyarrow.parquet as pq

    with page.expect_download() as dl:
        page.locator("#parquet-download").click()
    table = pq.read_table(dl.value.path())
    assert table.column_names == ref["columns"] and table.num_rows == len(ref["rows"])
    assert table.column("t").to_pylist() == [r[ti] for r in ref["rows"]]
    # tags and notes
    page.fill("#run-tags", "console-test, free")
    page.fill("#run-notes", "checked in the browser")
    page.click("#annot-form button[type=submit]")
    with api(lab) as c:
        wait_until(lambda: c.get(f"/runs/{run_id}").json()["tags"] == ["console-test", "free"],
                   20, "the tags to be saved")
        assert c.get(f"/runs/{run_id}").json()["notes"] == "checked in the browser"
    shot(page, "console-07-run-detail")


def test_compare_two_runs(page: Any, lab: Any) -> None:
    a, b = STATE["rt_run"], STATE["batch_run"]
    page.goto(f"{lab.url}/#/runs")
    page.wait_for_selector(f"#runs-table tr[data-run-id='{a}']")
    page.check(f"#runs-table tr[data-run-id='{a}'] input[type=checkbox]")
    assert page.locator("#compare-selected").is_disabled()
    page.check(f"#runs-table tr[data-run-id='{b}'] input[type=checkbox]")
    page.click("#compare-selected")
    page.wait_for_selector("#compare-metrics")
    page.wait_for_function("Number(document.querySelector('#compare-plots')?.dataset.plots) >= 4")
    wait_plots(page, "#compare-plots")
    head = page.locator("#compare-metrics thead").inner_text()
    assert f"run {a}" in head and f"run {b}" in head
    body = page.locator("#compare-metrics tbody").inner_text()
    assert "max tracking error, yaw" in body
    # both runs are drawn in each plot (legend has one entry per run)
    legend = page.locator("#compare-plots .uplot").first.locator(".u-legend").inner_text()
    assert f"run {a}" in legend and f"run {b}" in legend
    shot(page, "console-08-compare")


def test_keys_and_models_pages(page: Any, lab: Any) -> None:
    page.click("#nav a[data-page=keys]")
    page.wait_for_selector("#rotation-audit")
    audit = page.locator("#rotation-audit").inner_text()
    assert "keys.rotate" in audit
    shot(page, "console-09-keys")
    with api(lab) as c:
        r = c.post("/models", json={
            "name": "browser-test", "make_default": False, "coefficients": {
                "yaw": {"a_c": 0.01, "b_c": 0.0, "a_f": 0.02, "b_f": 50.0, "c_f": 0.0, "d_f": 0.0},
                "pitch": {"a_g": 0.05, "b_g": 1.0, "c_g": 0.0, "a_f": 0.01, "b_f": 40.0,
                          "c_f": 0.0, "d_f": 0.001, "e_f": 0.0}}})
        assert r.status_code == 201, r.text
        mid = r.json()["id"]
    page.click("#nav a[data-page=models]")
    page.wait_for_selector(f"#models-table tr[data-model-id='{mid}']")
    page.wait_for_selector("#model-curves .uplot")
    wait_plots(page, "#model-curves")
    page.click(f"#models-table tr[data-model-id='{mid}'] button:has-text('Make default')")
    with api(lab) as c:
        wait_until(lambda: (c.get("/models/default").json()["model"] or {}).get("id") == mid,
                   20, "the default model")
    page.wait_for_selector(f"#models-table tr[data-model-id='{mid}'] .pill:has-text('default')")
    shot(page, "console-10-models")
    assert not STATE["page_errors"], STATE["page_errors"]


def test_dark_mode_and_keyboard(browser: Any, lab: Any) -> None:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, color_scheme="dark")
    pg = ctx.new_page()
    pg.set_default_timeout(T)
    login(pg, lab)
    bg = pg.evaluate("getComputedStyle(document.body).backgroundColor")
    rgb = [int(x) for x in bg[bg.index("(") + 1:bg.index(")")].split(",")[:3]]
    assert sum(rgb) < 150, bg  # dark background
    # keyboard: Tab reaches the page links, Enter follows them
    pg.focus(".brand")
    pg.keyboard.press("Tab")
    pg.keyboard.press("Tab")
    assert pg.evaluate("document.activeElement.dataset.page") == "runs"
    pg.keyboard.press("Enter")
    pg.wait_for_selector("#runs-table")
    shot(pg, "console-11-runs-dark")
    pg.goto(f"{lab.url}/#/runs/{STATE['batch_run']}")
    pg.wait_for_function("Number(document.querySelector('#run-plots')?.dataset.points) > 10")
    shot(pg, "console-12-run-detail-dark")
    ctx.close()
    assert json.dumps(STATE.get("page_errors", [])) == "[]"
