"""The console's sweep view in headless Chromium against a real lab server on 127.0.0.1:
the sweep list, the points x metrics table (sorting), the metric-vs-field plot with one
line per value of a second field, opening a point's run, cancelling from the page."""

from __future__ import annotations

import time
from typing import Any

import browser_helpers as bh
import httpx
import pytest

pytestmark = pytest.mark.browser
browser, lab = bh.browser, bh.lab
T = 20_000


def api(lab: Any) -> httpx.Client:
    return httpx.Client(base_url=lab.url + "/api/v1", timeout=30.0,
                        headers={"Authorization": f"Bearer {lab.token}"})


def wait_sweep(c: httpx.Client, sid: int, timeout: float = 180) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sw = c.get(f"/sweeps/{sid}").json()
        if sw["status"] != "running":
            return sw
        time.sleep(0.2)
    raise AssertionError(f"sweep {sid} still running")


@pytest.fixture(scope="module")
def page(browser: Any, lab: Any) -> Any:
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = ctx.new_page()
    pg.set_default_timeout(T)
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    bh.login(pg, lab)
    errors.clear()  # the 401 of the first GET /auth/me, before logging in, is expected
    pg.errors = errors
    yield pg
    ctx.close()


@pytest.fixture(scope="module")
def sweep(lab: Any) -> dict[str, Any]:
    with api(lab) as c:
        r = c.post("/sweeps", json={
            "name": "period x mode",
            "base": {"scenario": "free-motion", "group": "safe-128", "duration_s": 0.4,
                     "f_model": "true"},
            "grid": {"period_s": [0.02, 0.01, 0.005], "mode": ["plain", "encrypted"]}})
        assert r.status_code == 201, r.text
        return wait_sweep(c, r.json()["id"])


def cell_texts(page: Any, col: int) -> list[str]:
    return page.eval_on_selector_all(
        "#sweep-table tbody tr", f"(rows) => rows.map((r) => r.cells[{col}].textContent)")


def test_list_and_table_sorting(page: Any, sweep: dict[str, Any]) -> None:
    assert sweep["status"] == "completed", sweep
    page.click("#nav a[data-page=sweeps]")
    row = page.wait_for_selector(f"#sweeps-table tr[data-sweep-id='{sweep['id']}']")
    assert "period_s × mode" in row.text_content() and "completed" in row.text_content()
    row.query_selector("a").click()
    page.wait_for_selector("#sweep-status[data-status=completed]")
    assert page.locator("#sweep-table tbody tr").count() == 6
    head = page.eval_on_selector_all("#sweep-table thead th", "(t) => t.map((x) => x.textContent)")
    assert head[:4] == ["# ▲", "period_s", "mode", "outcome"]
    assert "tracking_error_max_deg.yaw" in head and "compute_ms_mean.leader" in head
    page.click("#sweep-table button.sort[data-key='f:period_s']")
    assert [float(v) for v in cell_texts(page, 1)] == [0.005, 0.005, 0.01, 0.01, 0.02, 0.02]
    page.click("#sweep-table button.sort[data-key='f:period_s']")
    assert [float(v) for v in cell_texts(page, 1)] == [0.02, 0.02, 0.01, 0.01, 0.005, 0.005]
    col = head.index("tracking_error_max_deg.yaw")
    page.click("#sweep-table button.sort[data-key='m:tracking_error_max_deg.yaw']")
    want = sorted(p["metrics"]["tracking_error_max_deg.yaw"] for p in sweep["points"])
    got = [float(v) for v in cell_texts(page, col)]
    assert got == pytest.approx(want, rel=1e-3)  # the table shows 4 significant digits
    bh.shot(page, "console-sweeps-01-table")


def test_metric_vs_field_plot_one_line_per_value(page: Any, sweep: dict[str, Any]) -> None:
    page.select_option("#sweep-metric", "tracking_error_max_deg.yaw")
    page.select_option("#sweep-x", "period_s")
    page.select_option("#sweep-lines", "mode")
    page.wait_for_function("() => document.querySelector('#sweep-plot').uplot")
    data = page.evaluate("() => document.querySelector('#sweep-plot').uplot.data")
    labels = page.evaluate(
        "() => document.querySelector('#sweep-plot').uplot.series.map((s) => s.label)")
    assert data[0] == [0.005, 0.01, 0.02]
    assert labels[1:] == ["mode=encrypted", "mode=plain"]
    by = {(p["point"]["mode"], p["point"]["period_s"]):
          p["metrics"]["tracking_error_max_deg.yaw"] for p in sweep["points"]}
    for i, mode in enumerate(["encrypted", "plain"], start=1):
        assert data[i] == pytest.approx([by[(mode, x)] for x in data[0]])
    # the error grows with the period, in both modes (the seed's finding)
    assert data[2][0] < data[2][2] and data[1][0] < data[1][2]
    # a categorical x axis (mode), one line per period
    page.select_option("#sweep-x", "mode")
    page.select_option("#sweep-lines", "period_s")
    page.wait_for_function(
        "() => document.querySelector('#sweep-plot').uplot.series.length === 4")
    data = page.evaluate("() => document.querySelector('#sweep-plot').uplot.data")
    assert data[0] == [0, 1] and len(data) == 4
    assert data[1] == pytest.approx([by[("encrypted", 0.005)], by[("plain", 0.005)]])
    page.select_option("#sweep-lines", "")
    page.wait_for_function(
        "() => document.querySelector('#sweep-plot').uplot.series.length === 2")
    mean = page.evaluate("() => document.querySelector('#sweep-plot').uplot.data[1]")
    enc = [v for (m, _), v in by.items() if m == "encrypted"]
    assert mean[0] == pytest.approx(sum(enc) / 3)
    assert "mean over period_s" in page.text_content("#sweep-plot-note")
    bh.shot(page, "console-sweeps-02-plot")


def test_click_a_point_opens_its_run(page: Any, sweep: dict[str, Any]) -> None:
    row = page.locator("#sweep-table tbody tr").nth(2)
    run_id = row.get_attribute("data-run-id")
    row.locator("td").nth(3).click()
    page.wait_for_function(f"() => location.hash === '#/runs/{run_id}'")
    page.wait_for_selector(f"h1:has-text('{run_id}')")
    assert int(run_id) in [p["run_id"] for p in sweep["points"]]
    page.go_back()
    page.wait_for_selector("#sweep-status[data-status=completed]")


def test_cancel_from_the_page(page: Any, lab: Any) -> None:
    with api(lab) as c:
        sid = c.post("/sweeps", json={
            "base": {"scenario": "free-motion", "mode": "plain", "period_s": 0.001,
                     "duration_s": 120},
            "grid": {"seed": [1, 2, 3]}}).json()["id"]
        deadline = time.monotonic() + 60
        while not c.get(f"/sweeps/{sid}").json()["counts"].get("running"):
            assert time.monotonic() < deadline, "the first point never started"
            time.sleep(0.1)
        page.goto(f"{lab.url}/#/sweeps/{sid}")
        page.wait_for_selector("#sweep-status[data-status=running]")
        page.wait_for_function("() => !document.querySelector('#sweep-stop').disabled")
        page.click("#sweep-stop")
        page.wait_for_selector("#sweep-status[data-status=cancelled]", timeout=60_000)
        sw = c.get(f"/sweeps/{sid}").json()
    assert sorted(p["status"] for p in sw["points"]) == ["cancelled", "cancelled", "stopped"]
    assert sw["cancelled_by"]
    assert page.is_disabled("#sweep-cancel") and page.is_disabled("#sweep-stop")
    bh.shot(page, "console-sweeps-03-cancelled")
    assert not page.errors, page.errors
