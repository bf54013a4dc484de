"""The console shows the real-time preflight before Start and the runs' outcomes.

Real server subprocess, real headless Chromium (Playwright).
"""

from __future__ import annotations

import time
from typing import Any

import browser_helpers as bh
import httpx
import pytest

pytestmark = pytest.mark.browser
browser, lab = bh.browser, bh.lab
T = 30_000


def test_preflight_before_start_and_outcome_column(browser: Any, lab: Any) -> None:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    page.set_default_timeout(T)
    try:
        bh.login(page, lab)
        page.wait_for_selector("#trial-form")
        assert page.locator("#preflight").inner_text() == ""  # batch: no preflight
        page.select_option("#trial-form select[name=group]", "safe-128")
        page.fill("#trial-form input[name=period_ms]", "20")
        page.dispatch_event("#trial-form input[name=period_ms]", "change")
        assert page.locator("#preflight").inner_text() == ""  # still batch
        page.select_option("#trial-form select[name=kind]", "realtime")
        # a first estimate generates keys and Enc(Φ): seconds on a busy machine
        page.wait_for_selector("#preflight[data-feasible='true']", timeout=180_000)
        assert "OK" in page.locator("#preflight").inner_text()
        page.select_option("#trial-form select[name=group]", "ffdhe4096")
        page.fill("#trial-form input[name=period_ms]", "1")
        page.dispatch_event("#trial-form input[name=period_ms]", "change")
        page.wait_for_selector("#preflight[data-feasible='false']", timeout=180_000)
        text = page.locator("#preflight").inner_text()
        assert "too slow" in text and "shortest feasible period" in text
        bh.shot(page, "archive-01-preflight")
        # a finished batch run lists its outcome
        with httpx.Client(base_url=lab.url + "/api/v1", timeout=30,
                          headers={"Authorization": f"Bearer {lab.token}"}) as c:
            rid = c.post("/runs", json={"scenario": "free-motion", "mode": "plain",
                                        "duration_s": 0.5}).json()["id"]
            deadline = time.monotonic() + 60
            while c.get(f"/runs/{rid}").json()["status"] != "completed":
                assert time.monotonic() < deadline
                time.sleep(0.2)
            assert c.get(f"/runs/{rid}").json()["outcome"] == "completed"
        page.goto(lab.url + "/#/runs")
        page.wait_for_selector("th:has-text('outcome')")
        page.wait_for_selector(f"tr:has-text('{rid}') td:has-text('completed')")
    finally:
        ctx.close()
