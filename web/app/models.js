// Models page: plant models (identified f̂ coefficients), the default for new trials,
// identification runs, fitted curves over the measured points.
import * as api from "./api.js";
import { jointLimits } from "./columns.js";
import { fitWidth, paletteColor, timePlot, uPlot } from "./plots.js";
import { clear, fmt, fmtTime, h, outcomeOf, pill, requireRole, select, toast } from "./util.js";

/** The f̂ form of a coefficient dict: its ``form`` (encbilat/plant/nonlinear.py to_dict:
 * "cable_friction", "gravity_friction", "zero"), else told by its coefficients. */
export function formOf(c) {
  if (c && typeof c.form === "string") return c.form;
  if (c && ("a_g" in c || "e_f" in c)) return "gravity_friction";
  if (c && ("a_c" in c || "b_c" in c)) return "cable_friction";
  return "zero";
}

/** f(θ, ω) of one joint's coefficient dict, by its form (cable+friction, gravity+friction, zero). */
export function fOf(c) {
  const at = (x) => Math.atan(x);
  const form = formOf(c);
  if (form === "zero") return () => 0;
  if (form === "gravity_friction") {
    return (th, w) => (c.a_g ?? 0) * Math.sin((c.b_g ?? 1) * th + (c.c_g ?? 0)) + (c.a_f ?? 0) * at((c.b_f ?? 1) * w + (c.c_f ?? 0)) + (c.d_f ?? 0) * w + (c.e_f ?? 0);
  }
  return (th, w) => (c.a_c ?? 0) * th + (c.b_c ?? 0) + (c.a_f ?? 0) * at((c.b_f ?? 1) * w + (c.c_f ?? 0)) + (c.d_f ?? 0);
}

/** One line per joint of a stored model, whatever its arm: `joint (form): name=value …`
 * (the form is the coefficients' own, or told by them for a seed-shaped yaw/pitch). */
export function coefficientRows(coefficients) {
  return Object.entries(coefficients || {}).map(([j, c]) => h("div", { dataset: { joint: j } },
    `${j} (${formOf(c)}): `,
    Object.entries(c || {}).filter(([k]) => k !== "form").map(([k, v]) => `${k}=${fmt(v, 3)}`).join(" ")));
}

/** Measured points of an identification run, if its metrics carry them. */
function measured(run, joint, axis) {
  const m = run && run.metrics;
  const src = m && (m.points || m.measured || m.ident_points);
  const j = src && src[joint];
  if (!j) return null;
  const x = j[axis] || j[axis === "omega" ? "velocity" : "angle"];
  const y = j.f || j.tau || j.torque;
  return Array.isArray(x) && Array.isArray(y) ? { x, y } : null;
}

/** The fitted curves of one joint: static part vs θ, friction vs ω (what the fit saw),
 * chosen by the coefficients' form, not by the joint's name. */
export function fitCurves(joint, c) {
  const at = Math.atan;
  const lin = (lo, hi) => Array.from({ length: 201 }, (_, i) => lo + ((hi - lo) * i) / 200);
  const form = formOf(c);
  let stat, fric;
  if (form === "gravity_friction") {
    stat = (th) => c.a_g * Math.sin(c.b_g * th + c.c_g);
    fric = (w) => c.a_f * at(c.b_f * w + c.c_f) + c.d_f * w + c.e_f;
  } else if (form === "cable_friction") {
    stat = (th) => c.a_c * th + c.b_c;
    fric = (w) => c.a_f * at(c.b_f * w + c.c_f) + c.d_f;
  } else {
    stat = () => 0; fric = () => 0;
  }
  return { theta: { stat }, omega: { fric }, lin };
}

/** The θ range and the rest angle a joint's curves are drawn over: its limits from the
 * arm presets (GET /api/v1/arms), else ±2.1 rad around 0. */
export function thetaRange(limits, joint) {
  const j = limits && limits.get(joint);
  return j ? { lo: j.theta_min, hi: j.theta_max, th0: j.theta0 } : { lo: -2.1, hi: 2.1, th0: 0 };
}

export async function render(main, { session } = {}) {
  const user = session && session.user;
  const listEl = h("div#models-list");
  const fitEl = h("div#model-fit");
  const identEl = h("div#ident-runs");
  const curvesEl = h("div.plots#model-curves");
  main.append(h("div.page-head", h("h1", "Plant models")),
    h("div.detail-grid",
      h("section.card.span2", h("h2", "Models (f̂ coefficients)"), listEl),
      h("section.card", h("h2", "Identification runs"), identEl),
      h("section.card.span2", h("h2", "Fit a model on the server"), fitEl)),
    h("section.card", h("h2", "Fitted curves ", h("small.muted#curves-title", "choose a model")), curvesEl));

  let plots = [];
  let fitPlots = [];
  async function showCurves(model) {
    for (const u of plots) u.destroy();
    plots = [];
    clear(curvesEl);
    document.getElementById("curves-title").textContent = `model ${model.id} · ${model.name}`;
    let run = null;
    if (model.ident_run_id) run = await api.getRun(model.ident_run_id).catch(() => null);
    const limits = await jointLimits();
    for (const [joint, coeffs] of Object.entries(model.coefficients || {})) {
      const f = fOf(coeffs);
      const range = thetaRange(limits, joint);
      const th0 = range.th0;
      for (const axis of ["omega", "theta"]) {
        const xs = [];
        const lo = axis === "omega" ? -1 : range.lo, hi = axis === "omega" ? 1 : range.hi;
        for (let i = 0; i <= 200; i++) xs.push(lo + ((hi - lo) * i) / 200);
        const fit = [xs, xs.map((x) => (axis === "omega" ? f(th0, x) : f(x, 0)))];
        const pts = measured(run, joint, axis);
        const series = [{ label: "fitted f̂", color: paletteColor(0), spanGaps: true }];
        let data = fit;
        if (pts) {
          const order = pts.x.map((_, i) => i).sort((a, b) => pts.x[a] - pts.x[b]);
          data = uPlot.join([fit, [order.map((i) => pts.x[i]), order.map((i) => pts.y[i])]]);
          series.push({ label: "measured", color: paletteColor(1), pointsOnly: true });
        }
        const box = h("div.plot-box", { dataset: { plot: `${joint}-${axis}` } });
        curvesEl.append(box);
        const u = timePlot(box, { title: `${joint}: f̂ vs ${axis === "omega" ? "ω (rad/s)" : "θ (rad)"}`, height: 170, xLabel: axis === "omega" ? "ω (rad/s)" : "θ (rad)", yLabel: "Nm", series, data });
        plots.push(u);
      }
    }
    if (!plots.length) curvesEl.append(h("p.muted", "This model has no coefficients."));
    requestAnimationFrame(() => fitWidth(plots));
  }

  async function load() {
    const [models, ident] = await Promise.all([api.models(), api.identRuns().catch(() => [])]);
    const items = api.listOf(models).items;
    clear(listEl).append(h("table.data.compact#models-table",
      h("thead", h("tr", h("th.num", "id"), h("th", "name"), h("th", "created"), h("th", "ident run"), h("th", "coefficients"), h("th", "default"), h("th", ""))),
      h("tbody", items.length ? items.map((m) => h("tr", { dataset: { modelId: m.id } },
        h("td.num", String(m.id)), h("td", m.name), h("td", fmtTime(m.created)),
        h("td", m.ident_run_id ? h("a", { href: `#/runs/${m.ident_run_id}` }, String(m.ident_run_id)) : "—"),
        h("td.mono.small", coefficientRows(m.coefficients)),
        h("td", m.is_default ? pill("normal", "default") : ""),
        h("td", h("div.actions",
          h("button.btn.btn-small", { type: "button", on: { click: () => showCurves(m) } }, "Curves"),
          m.is_default ? null : h("button.btn.btn-small", { type: "button", on: { click: async () => {
            try { await api.setDefaultModel(m.id); toast(`model ${m.id} is the default`, "ok"); load(); } catch (e) { toast(e.message, "error"); }
          } } }, "Make default")))))
        : h("tr", h("td.muted", { colspan: 7 }, "No models yet. Run an identification trial (ident-static, ident-velocity) and store its fit.")))),
    h("div.actions", h("button.btn", { type: "button", on: { click: async () => {
      try { await api.clearDefaultModel(); toast("no default model: trials use their built-in f̂", "ok"); load(); } catch (e) { toast(e.message, "error"); }
    } } }, "Use built-in f̂ (clear default)")));
    for (const b of listEl.querySelectorAll("button")) if (!/Curves/.test(b.textContent)) requireRole(b, user, "operator", "Changing the default model");
    const runs = api.listOf(ident).items;
    fitForm(runs);
    clear(identEl).append(runs.length ? h("ul.plain", runs.map((r) => h("li", h("a", { href: `#/runs/${r.id}` }, `run ${r.id}`), ` ${r.scenario} `, pill(outcomeOf(r)))))
      : h("p.muted", "No identification runs yet (scenarios ident-static / ident-velocity)."));
    const def = items.find((m) => m.is_default) || items[0];
    if (def && !plots.length) showCurves(def);
  }
  // ---- fit from an ident-static and an ident-velocity run ------------------------------
  async function fitForm(runs) {
    const done = runs.filter((r) => r.status === "completed");
    const opts = (kind) => done.filter((r) => r.scenario === kind).map((r) => ({ value: r.id, label: `run ${r.id} · ${fmtTime(r.created)}` }));
    const st = opts("ident-static"), ve = opts("ident-velocity");
    if (fitEl.dataset.built === String(st.length + ve.length)) return; // keep a shown fit
    fitEl.dataset.built = String(st.length + ve.length);
    clear(fitEl);
    if (!st.length || !ve.length) {
      fitEl.append(h("p.muted#fit-missing", "A fit needs a completed ident-static and a completed ident-velocity run: start them on the Live page (kind batch)."));
      return;
    }
    const sSel = select("static_run_id", st, st[0].value), vSel = select("velocity_run_id", ve, ve[0].value);
    const nameIn = h("input", { name: "name", value: "fitted", maxlength: "100", required: true });
    const defIn = h("input", { type: "checkbox", name: "make_default" });
    const btn = h("button.btn.btn-primary#fit-go", { type: "submit" }, "Fit and store");
    const out = h("div#fit-result");
    const form = h("form.filters#fit-form", { on: { submit: async (e) => {
      e.preventDefault();
      btn.disabled = true;
      clear(out).append(h("p.muted", "fitting on the server…"));
      try {
        const r = await api.post("models/fit", { static_run_id: Number(sSel.value), velocity_run_id: Number(vSel.value), name: nameIn.value.trim(), make_default: defIn.checked });
        showFit(r, out);
        toast(`model ${r.model ? r.model.id : ""} fitted from runs ${sSel.value} and ${vSel.value}`, "ok");
        await load();
      } catch (ex) { clear(out).append(h("p.error#fit-error", ex.message)); }
      finally { btn.disabled = false; requireRole(btn, user, "operator", "Fitting a model"); }
    } } },
    h("label", "static run ", sSel), h("label", "velocity run ", vSel), h("label", "name ", nameIn),
    h("label", defIn, " make it the default"), h("div.actions", btn));
    requireRole(btn, user, "operator", "Fitting a model");
    fitEl.append(form, out);
  }

  function showFit(r, out) {
    for (const u of fitPlots) u.destroy();
    fitPlots = [];
    clear(out);
    const res = r.residuals || {};
    out.append(h("p#fit-summary", r.model ? `stored as model ${r.model.id} “${r.model.name}”` : "not stored",
      r.arm ? ` · arm ${r.arm}` : "", " · residual RMS: ",
      Object.entries(res).map(([j, v]) => `${j} ${fmt(v.static_rms_nm)} / ${fmt(v.velocity_rms_nm)} Nm`).join(", ")));
    const grid = h("div.plots#fit-plots");
    out.append(grid);
    for (const [joint, c] of Object.entries(r.models || {})) {
      const pts = (r.points || {})[joint] || {};
      const fc = fitCurves(joint, c);
      for (const axis of ["theta", "omega"]) {
        const p = pts[axis];
        if (!p || !p.x.length) continue;
        const lo = Math.min(...p.x), hi = Math.max(...p.x);
        const xs = fc.lin(lo, hi);
        const f = axis === "theta" ? fc.theta.stat : fc.omega.fric;
        const order = p.x.map((_, i) => i).sort((a, b) => p.x[a] - p.x[b]);
        const data = uPlot.join([[xs, xs.map(f)], [order.map((i) => p.x[i]), order.map((i) => p.y[i])]]);
        const box = h("div.plot-box", { dataset: { plot: `fit-${joint}-${axis}` } });
        grid.append(box);
        const xl = axis === "theta" ? "θ [rad]" : "ω [rad/s]";
        fitPlots.push(timePlot(box, {
          title: `${joint}: ${axis === "theta" ? "static part (gravity / cable spring)" : "friction"} — fit over measured`,
          xLabel: xl, yLabel: "τ̂d [Nm]", data,
          series: [{ label: "fit", color: paletteColor(0), spanGaps: true }, { label: "measured", color: paletteColor(1), pointsOnly: true }],
        }));
      }
    }
    requestAnimationFrame(() => fitWidth(fitPlots));
  }

  await load();
  return () => { for (const u of [...plots, ...fitPlots]) u.destroy(); };
}
