"""The console's ES modules in headless Chromium, without a lab server.

``web/`` is served to the page from disk by Playwright request routing (origin
``http://console.test``), so these tests are fast and need no network. They check the
pieces the pages are built from against Python references: the ring buffer, the live
snapshot parsing, sample normalization, plot grouping, and f̂(θ, ω) against
:mod:`encbilat.plant.nonlinear`. Each saves a screenshot to ``test-artifacts/``.
"""

from __future__ import annotations

import mimetypes
from pathlib import Path
from typing import Any

import browser_helpers as bh
import numpy as np
import pytest

from encbilat.plant.nonlinear import CableFrictionModel, GravityFrictionModel
from encbilat.record import column_meta

pytestmark = pytest.mark.browser
browser = bh.browser  # one browser per session

ORIGIN = "http://console.test"
TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html"}


def _serve_web(route: Any) -> None:
    path = route.request.url[len(ORIGIN):].split("?")[0]
    if path.startswith("/vendor/uplot/"):
        file = bh.UPLOT_DIST / path[len("/vendor/uplot/"):]
    else:
        file = bh.WEB / path.lstrip("/")
    file = file.resolve()
    if not file.is_file() or bh.WEB.resolve() not in file.parents:
        route.fulfill(status=404, body="not found")
        return
    ctype = TYPES.get(file.suffix) or mimetypes.guess_type(file.name)[0] or "text/plain"
    route.fulfill(status=200, body=file.read_bytes(), headers={"content-type": ctype})


HARNESS = """<!doctype html><html><head><meta charset="utf-8">
<link rel="stylesheet" href="/vendor/uplot/uPlot.min.css">
<link rel="stylesheet" href="/app/console.css">
<script type="importmap">{"imports": {"uplot": "/vendor/uplot/uPlot.esm.js"}}</script>
</head><body><main id="main"><section class="card"><h2>harness</h2>
<div class="plots" id="plots"></div></section></main></body></html>"""


@pytest.fixture(scope="module")
def page(browser: Any) -> Any:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})

    def handler(route: Any) -> None:
        if route.request.url.rstrip("/") == ORIGIN:
            route.fulfill(status=200, body=HARNESS, headers={"content-type": "text/html"})
        else:
            _serve_web(route)

    ctx.route(ORIGIN + "/**", handler)
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(ORIGIN + "/")
    yield pg
    assert not errors, errors
    ctx.close()


def test_ring_buffer_wraps_in_order(page: Any) -> None:
    out = page.evaluate("""async () => {
      const { Ring } = await import('/app/ring.js');
      const r = new Ring(5, ['t', 'y']);
      for (let i = 0; i < 8; i++) r.push({ t: i, y: i * 10 });
      r.push({ t: 8 });              // y missing -> gap (null)
      const [t, y] = r.view();
      return { t: [...t], y: [...y], count: r.count, total: r.total, has: r.has('y') };
    }""")
    assert out["t"] == [4, 5, 6, 7, 8]
    assert out["y"] == [40, 50, 60, 70, None]
    assert (out["count"], out["total"], out["has"]) == (5, 9, True)
    bh.shot(page, "console-units-01-ring")


def test_live_snapshot_parsing(page: Any) -> None:
    out = page.evaluate("""async () => {
      const { extractSamples } = await import('/app/live.js');
      return [
        extractSamples({ run_id: 1, t: 0.5, theta_l_yaw: 0.1, epoch_l: 2 }).length,
        extractSamples({ run_id: 2, status: 'running', progress: 0.3 }).length,
        extractSamples({ run_id: 3, kind: 'realtime', t: 1, theta_f_yaw: 3 }),
        extractSamples(null).length,
      ];
    }""")
    # the documented shape only (server/live.py LiveMessage): an active run is one sample
    assert out[0] == 1 and out[1] == 0 and out[3] == 0
    assert out[2] == [{"run_id": 3, "kind": "realtime", "t": 1, "theta_f_yaw": 3}]
    bh.shot(page, "console-units-02-live-parse")


def test_samples_normalization_and_groups(page: Any) -> None:
    cols = ["t", "theta_l_yaw", "theta_f_yaw", "omega_l_yaw", "omega_f_yaw", "sink_deg"]
    out = page.evaluate("""async (meta) => {
      const { normalizeSamples } = await import('/app/api.js');
      const { plotGroups } = await import('/app/channels.js');
      const s = normalizeSamples({ columns: ['t', 'theta_l_yaw', 'theta_f_yaw', 'omega_l_yaw',
        'omega_f_yaw', 'sink_deg'], rows: [[0, 1, 2, 3, 4, null], [1, 5, 6, 7, 8, 9]] });
      const groups = plotGroups(s.columns, new Map(meta.map((m) => [m.name, m])));
      return { n: s.n, sink: [...s.cols.sink_deg], f: [...s.cols.theta_f_yaw],
               groups: groups.map((g) => [g.id, g.series.map((x) => x.col || x.label)]),
               labels: Object.fromEntries(groups.map((g) => [g.id, g.yLabel])) };
    }""", column_meta(cols))
    assert out["n"] == 2 and out["f"] == [2, 6]
    assert out["sink"][0] is None or out["sink"][0] != out["sink"][0]  # NaN/None gap
    groups = dict((g, s) for g, s in out["groups"])
    assert groups["theta-yaw"] == ["theta_l_yaw", "theta_f_yaw"]
    assert groups["error"] == ["yaw"]  # derived θf − θl (pitch columns absent)
    assert ["omega_l_yaw", "omega_f_yaw"] in groups.values()  # leader/follower pair
    assert ["sink_deg"] in groups.values()
    # axis labels carry the displayed unit from the server's column table
    assert out["labels"]["theta-yaw"] == "θ [°]" and out["labels"]["error"] == "θf − θl [°]"
    assert out["labels"]["omega-yaw"] == "ω [°/s]"
    bh.shot(page, "console-units-03-groups")


def test_fhat_matches_the_library_models(page: Any) -> None:
    yaw = CableFrictionModel(a_c=0.012, b_c=-0.003, a_f=0.02, b_f=40.0, c_f=0.1, d_f=0.001)
    pitch = GravityFrictionModel(a_g=0.05, b_g=1.1, c_g=0.05, a_f=0.01, b_f=30.0, c_f=-0.2,
                                 d_f=0.004, e_f=0.002)
    th = np.linspace(-1.5, 1.5, 7)
    w = np.linspace(-1.0, 1.0, 7)
    got = page.evaluate("""async ([cy, cp, th, w]) => {
      const { fOf } = await import('/app/models.js');
      const fy = fOf(cy), fp = fOf(cp);
      return [th.map((x, i) => fy(x, w[i])), th.map((x, i) => fp(x, w[i]))];
    }""", [yaw.coefficients(), pitch.coefficients(), th.tolist(), w.tolist()])
    np.testing.assert_allclose(got[0], yaw.evaluate(th, w), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got[1], pitch.evaluate(th, w), rtol=1e-12, atol=1e-15)
    bh.shot(page, "console-units-04-fhat")


def test_live_plot_redraws_from_ring(page: Any) -> None:
    # a plot fed like the live page: 900-sample ring, several redraws, data shown in order
    out = page.evaluate("""async () => {
      const { Ring } = await import('/app/ring.js');
      const { timePlot } = await import('/app/plots.js');
      const el = document.createElement('div'); el.className = 'plot-box';
      document.getElementById('plots').append(el);
      const r = new Ring(900, ['t', 'a', 'b']);
      const u = timePlot(el, { title: 'ring → uPlot', live: true, height: 160,
        series: [{ label: 'a', color: '#2f6fd6' }, { label: 'b', color: '#e0781f' }] });
      for (let k = 0; k < 1500; k++) {
        r.push({ t: k / 50, a: Math.sin(k / 20), b: Math.cos(k / 20) });
        if (k % 10 === 0) u.setData(r.view().map((x) => x.slice()));
      }
      u.setData(r.view().map((x) => x.slice()));
      await new Promise((res) => requestAnimationFrame(() => requestAnimationFrame(res)));
      return { n: u.data[0].length, t0: u.data[0][0], t1: u.data[0][899],
               xmin: u.scales.x.min, xmax: u.scales.x.max };
    }""")
    assert out["n"] == 900
    assert out["t0"] == pytest.approx(600 / 50) and out["t1"] == pytest.approx(1499 / 50)
    assert out["xmin"] == pytest.approx(out["t0"]) and out["xmax"] == pytest.approx(out["t1"])
    bh.shot(page, "console-units-05-live-plot")


def test_web_assets_are_local() -> None:
    # no CDN: every script/style the console loads is served by the lab server
    html = (bh.WEB / "index.html").read_text(encoding="utf-8")
    assert "http://" not in html and "https://" not in html
    for js in Path(bh.WEB / "app").glob("*.js"):
        text = js.read_text(encoding="utf-8")
        assert "https://" not in text and "http://" not in text, js
    for name in ("uPlot.esm.js", "uPlot.min.css"):
        assert (bh.UPLOT_DIST / name).is_file(), name


def test_tick_labels_are_distinct_for_tiny_values(page: Any) -> None:
    out = page.evaluate("""async () => {
      const { tickValues, readout } = await import('/app/plots.js');
      return [tickValues([-2e-14, -1e-14, 0, 1e-14, 2e-14]), tickValues([-0.5, 0, 0.5, 1]),
              tickValues([-1e-4, -5e-5, 0, 5e-5]), readout(1.234e-14), readout(-0.0),
              readout(12.3456)];
    }""")
    tiny, normal, small = out[0], out[1], out[2]
    assert len(set(tiny)) == 5 and "e-14" in tiny[0] and tiny[2] == "0"
    assert normal == ["-0.5", "0", "0.5", "1.0"] or normal == ["-0.5", "0", "0.5", "1"]
    assert len(set(small)) == 4 and "-0" not in small
    assert out[3] == "1.234e-14" and out[4] == "0" and out[5] == "12.35"


def test_fhat_curves_by_form_and_references_by_joint(page: Any) -> None:
    # an elbow with the pitch's form: its curves come from the dict's form, not its name
    elbow = GravityFrictionModel(a_g=0.03, b_g=1.0, c_g=-1.5707963, a_f=0.004, b_f=50.0,
                                 c_f=0.0, d_f=0.008, e_f=0.0)
    th = np.linspace(0.4, 1.9, 7)
    w = np.linspace(-1.0, 1.0, 7)
    out = page.evaluate("""async ([ce, th, w]) => {
      const m = await import('/app/models.js');
      const ch = await import('/app/channels.js');
      const runs = await import('/app/runs.js');
      const fc = m.fitCurves('elbow', ce);
      const lim = new Map([['elbow', { theta_min: 0.35, theta_max: 1.92, theta0: 1.05 }]]);
      const refs = ch.references({ tracking_error_max_deg: { yaw: 0.3, shoulder: 0.5, elbow: 1 } });
      return {
        form: m.formOf(ce), formOld: m.formOf({ a_c: 1, b_c: 0, a_f: 0, b_f: 1, c_f: 0, d_f: 0 }),
        f: th.map((x, i) => m.fOf(ce)(x, w[i])),
        stat: th.map((x) => fc.theta.stat(x)), fric: w.map((x) => fc.omega.fric(x)),
        range: m.thetaRange(lim, 'elbow'), fallback: m.thetaRange(lim, 'wrist'),
        refs: refs.slice(0, 3).map((r) => [r.key, r.ref, r.ok ? r.ok(0.5) : null]),
        seedRefs: ch.REFERENCES.slice(0, 2).map((r) => r.key),
        cols: runs.errorColumns([
          { metrics: { tracking_error_max_deg: { yaw: 1, elbow: 2 } } },
          { metrics: { tracking_error_max_deg: { shoulder: 1 } } }]).map((c) => c.key),
      };
    }""", [elbow.to_dict(), th.tolist(), w.tolist()])
    assert out["form"] == "gravity_friction" and out["formOld"] == "cable_friction"
    np.testing.assert_allclose(out["f"], elbow.evaluate(th, w), rtol=1e-12, atol=1e-15)
    # the static part is the gravity term, the friction part the rest (f = stat + fric)
    np.testing.assert_allclose(out["stat"], 0.03 * np.sin(th - 1.5707963), rtol=1e-12)
    np.testing.assert_allclose(out["fric"], 0.004 * np.arctan(50.0 * w) + 0.008 * w,
                               rtol=1e-12, atol=1e-15)
    assert out["range"] == {"lo": 0.35, "hi": 1.92, "th0": 1.05}
    assert out["fallback"] == {"lo": -2.1, "hi": 2.1, "th0": 0}
    assert out["refs"] == [["tracking_error_max_deg.yaw", "±1°", True],
                           ["tracking_error_max_deg.shoulder", "—", None],
                           ["tracking_error_max_deg.elbow", "—", None]]
    assert out["seedRefs"] == ["tracking_error_max_deg.yaw", "tracking_error_max_deg.pitch"]
    assert out["cols"] == ["metrics.tracking_error_max_deg.yaw",
                           "metrics.tracking_error_max_deg.elbow",
                           "metrics.tracking_error_max_deg.shoulder"]
