"""Fitting a plant model on the server from identification runs (POST /models/fit).

A real ``encbilat serve`` with the real trial backend runs an ``ident-static`` and an
``ident-velocity`` trial; the server fits f̂ from their stored samples with
:func:`encbilat.trial.ident.fit_from_records`. The fit must match the library's own fit
of the same test (the ident trial's metrics), and bad requests get a 422 naming the
field. The console's Models page then fits and plots it (headless Chromium).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import browser_helpers as bh
import httpx
import numpy as np
import pytest
from test_server_fakes import LabServer, wait_run

from encbilat.plant.nonlinear import model_from_dict

browser = bh.browser


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    server = LabServer(tmp_path_factory.mktemp("fitlab"),
                       backend="server.trials:EncbilatTrialBackend").start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def runs(lab: LabServer) -> dict[str, Any]:
    with lab.client(lab.admin_token) as c:
        out = {}
        for kind in ("ident-static", "ident-velocity"):
            r = c.post("/runs", json={"scenario": kind, "mode": "plain", "period_s": 0.005})
            assert r.status_code == 201, r.text
            out[kind] = wait_run(c, r.json()["id"], timeout=300)
            assert out[kind]["status"] == "completed", out[kind]
        r = c.post("/runs", json={"scenario": "free-motion", "mode": "plain", "duration_s": 0.5})
        out["teleop"] = wait_run(c, r.json()["id"])
        return out


def test_fit_from_stored_runs_matches_the_library(lab: LabServer, runs: dict) -> None:
    s, v = runs["ident-static"]["id"], runs["ident-velocity"]["id"]
    with lab.client(lab.admin_token) as c:
        r = c.post("/models/fit", json={"static_run_id": s, "velocity_run_id": v,
                                        "name": "server-fit", "make_default": True})
        assert r.status_code == 201, r.text
        fit = r.json()
        # the trial's own fit used the complete test; the stored record is cut to the
        # shorter joint's length, so compare the functions, not single coefficients
        ref = runs["ident-velocity"]["metrics"]["models"]
        for joint in ("yaw", "pitch"):
            want, got = model_from_dict(ref[joint]), model_from_dict(
                {"form": ref[joint]["form"], **fit["models"][joint]})
            th = np.radians(np.linspace(-60, 60, 25) if joint == "yaw" else
                            np.linspace(15, 75, 25))
            T, W = np.meshgrid(th, np.linspace(-0.8, 0.8, 33))
            fw, fg = want.evaluate(T, W), got.evaluate(T, W)
            assert np.max(np.abs(fg - fw)) < 0.05 * np.max(np.abs(fw)), joint
            res = fit["residuals"][joint]
            assert 0 <= res["static_rms_nm"] < 0.01 and 0 <= res["velocity_rms_nm"] < 0.01
            pts = fit["points"][joint]
            assert len(pts["theta"]["x"]) >= 4 and len(pts["omega"]["x"]) > 20
        model = fit["model"]
        assert model["name"] == "server-fit" and model["ident_run_id"] == s
        assert c.get("/models/default").json()["model"]["id"] == model["id"]
        assert model["coefficients"] == fit["models"]


@pytest.mark.parametrize("body, field", [
    ({"static_run_id": "VEL", "velocity_run_id": "VEL"}, "static_run_id"),
    ({"static_run_id": "STAT", "velocity_run_id": "TELEOP"}, "velocity_run_id"),
    ({"static_run_id": 999999, "velocity_run_id": "VEL"}, "static_run_id"),
    ({"static_run_id": "STAT"}, "velocity_run_id"),
    ({"static_run_id": "STAT", "velocity_run_id": "VEL", "bogus": 1}, "bogus"),
])
def test_bad_fit_requests_are_422(lab: LabServer, runs: dict, body: dict, field: str) -> None:
    ids = {"STAT": runs["ident-static"]["id"], "VEL": runs["ident-velocity"]["id"],
           "TELEOP": runs["teleop"]["id"]}
    body = {k: ids.get(v, v) if isinstance(v, str) else v for k, v in body.items()}
    with lab.client(lab.admin_token) as c:
        n_models = len(c.get("/models").json())
        r = c.post("/models/fit", json=body)
        assert r.status_code == 422, r.text
        assert field in r.text
        assert len(c.get("/models").json()) == n_models  # nothing stored


def test_viewer_cannot_fit(lab: LabServer, runs: dict) -> None:
    with lab.client(lab.make_token("viewer", "v")) as c:
        r = c.post("/models/fit", json={"static_run_id": runs["ident-static"]["id"],
                                        "velocity_run_id": runs["ident-velocity"]["id"]})
        assert r.status_code == 403


@pytest.mark.browser
def test_models_page_fits_and_plots(browser: Any, lab: LabServer, runs: dict) -> None:
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = ctx.new_page()
    pg.set_default_timeout(60_000)
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    bh.login(pg, lab, hash_="#/models", timeout_ms=None)
    pg.wait_for_selector("#fit-form")
    pg.fill("#fit-form input[name=name]", "from-the-console")
    pg.click("#fit-go")
    pg.wait_for_selector("#fit-summary:has-text('stored as model')")
    pg.wait_for_selector("#models-table td:text-is('from-the-console')")
    n = pg.evaluate("""() => [...document.querySelectorAll('#fit-plots .plot-box')].map((b) =>
        [b.dataset.plot, b.uplot.data[1].filter((v) => v != null).length,
         b.uplot.data[2].filter((v) => v != null).length])""")
    assert {p[0] for p in n} == {"fit-yaw-theta", "fit-yaw-omega", "fit-pitch-theta",
                                 "fit-pitch-omega"}
    assert all(fit > 100 and meas >= 4 for _, fit, meas in n), n
    bh.shot(pg, "models-fit")
    assert not errors, errors
    ctx.close()
    with httpx.Client(base_url=lab.url + "/api/v1",
                      headers={"Authorization": f"Bearer {lab.admin_token}"}) as c:
        assert any(m["name"] == "from-the-console" for m in c.get("/models").json())
