// Compare 2-4 runs: signals overlaid (aligned at each run's start), metrics side by side.
import * as api from "./api.js";
import { getPath, plotGroups, references, toPlot } from "./channels.js";
import { loadMeta, signalChooser } from "./columns.js";
import { LinkedX, fitWidth, paletteColor, timePlot, uPlot } from "./plots.js";
import { clear, fmt, h, outcomeOf, pill } from "./util.js";

const MAX_POINTS = 2000;
/** Overlay signals for the compare view, from the column metadata: per plot group the
 * follower's series (and derived ones); groups without sides keep all their series. */
export function compareSignals(columns, meta) {
  const out = [];
  for (const g of plotGroups(columns, meta)) {
    const hasF = g.series.some((x) => x.side === "follower");
    for (const ser of g.series) {
      if (hasF && ser.side === "leader") continue;
      if (g.quantity === "tau_e" && ser.derive) continue;
      out.push({ id: `${g.id}-${String(ser.col || ser.label).replace(/\W+/g, "_")}`, group: g.id, hidden: g.hidden,
        title: `${g.title} — ${ser.label}`, yLabel: g.yLabel, scale: g.scale,
        get: (c) => (ser.col ? c[ser.col] : ser.needs.every((n) => c[n]) ? ser.derive(c) : null) });
    }
  }
  return out;
}

async function picker(main) {
  const r = await api.listRuns({ limit: 50 });
  const { items } = api.listOf(r, "runs");
  const chosen = new Set();
  const go = h("button.btn.btn-primary#compare-go", { type: "button", disabled: true, on: { click: () => { location.hash = `#/compare?ids=${[...chosen].join(",")}`; } } }, "Compare");
  const list = h("ul.pick", items.map((run) => h("li", h("label",
    h("input", { type: "checkbox", on: { change: (e) => { if (e.target.checked) chosen.add(run.id); else chosen.delete(run.id); go.disabled = chosen.size < 2 || chosen.size > 4; } } }),
    ` run ${run.id} · ${run.scenario} · ${run.mode} · ${run.group} `, pill(outcomeOf(run))))));
  main.append(h("section.card", h("h2", "Compare runs"), h("p.muted", "Choose 2–4 runs."), list, h("div.actions", go)));
}

export async function render(main, { query, session }) {
  const ids = (query.get("ids") || "").split(",").map(Number).filter((x) => Number.isInteger(x) && x > 0);
  if (ids.length < 2) { await picker(main); return undefined; }
  const cmp = await api.compare(ids);
  const runs = cmp.runs || [];
  const metrics = cmp.metrics || {};

  // ---- metrics side by side ---------------------------------------------------------
  // the joints the compared runs have (their per-joint tracking error rows)
  const tracked = Object.keys(metrics).filter((k) => k.startsWith("tracking_error_max_deg.")).map((k) => [k.slice(23), 0]);
  const refByKey = Object.fromEntries(references({ tracking_error_max_deg: Object.fromEntries(tracked) }).map((r) => [r.key, r]));
  const keys = Object.keys(metrics).sort((a, b) => (refByKey[b] ? 1 : 0) - (refByKey[a] ? 1 : 0) || a.localeCompare(b));
  const table = h("table.data.compact#compare-metrics",
    h("thead", h("tr", h("th", "metric"), h("th", "seed"), runs.map((r, i) => h("th.num", { style: `border-bottom: 3px solid ${paletteColor(i)}` }, h("a", { href: `#/runs/${r.id}` }, `run ${r.id}`))))),
    h("tbody",
      h("tr", h("th", "scenario / mode / group"), h("td"), runs.map((r) => h("td.num", `${r.scenario} · ${r.mode} · ${r.group}`))),
      h("tr", h("th", "period (ms)"), h("td"), runs.map((r) => h("td.num", fmt((r.period_s || 0) * 1000)))),
      h("tr", h("th", "outcome"), h("td"), runs.map((r) => h("td.num", pill(outcomeOf(r))))),
      keys.map((k) => h("tr", h("th", refByKey[k]?.label ?? k), h("td.muted", refByKey[k]?.ref ?? ""), (metrics[k] || []).map((v) => h("td.num", fmt(v)))))));

  const plotsEl = h("div.plots#compare-plots", { dataset: { runs: String(runs.length) } });
  const chooserSlot = h("div#compare-chooser");
  main.append(
    h("div.page-head", h("h1", `Compare runs ${ids.join(", ")}`), h("div.actions", h("a.btn", { href: "#/runs" }, "‹ Runs"))),
    h("section.card", h("h2", "Metrics"), h("div.table-wrap", table)),
    h("section.card", h("h2", "Signals ", h("small.muted", "aligned at each run's start")), chooserSlot, plotsEl));

  // ---- overlaid signals --------------------------------------------------------------
  const data = await Promise.all(runs.map(async (r) => {
    const full = await api.getRun(r.id);
    const n = full.n_samples || 0;
    if (!n) return null;
    return api.samples(r.id, { every: Math.max(1, Math.ceil(n / MAX_POINTS)) });
  }));
  const meta = await loadMeta().catch(() => null);
  const allCols = [...new Set(data.flatMap((s) => (s ? s.columns : [])))];
  const signals = compareSignals(allCols, meta);
  const chooser = signalChooser(h, signals, session && session.user, "compare", (gid, on) => {
    const box = plotsEl.querySelector(`[data-plot="${gid}"]`);
    if (box) { box.hidden = !on; if (on) requestAnimationFrame(onResize); }
  });
  chooserSlot.append(chooser.el);
  const link = new LinkedX();
  const plots = [];
  for (const sig of signals) {
    const tables = [], series = [];
    data.forEach((s, i) => {
      const y = s && sig.get(s.cols);
      if (!s || !y || !s.cols.t || !s.n) return;
      const t0 = s.cols.t[0];
      tables.push([Array.from(s.cols.t, (v) => v - t0), toPlot(y, sig.scale)]);
      series.push({ label: `run ${runs[i].id}`, color: paletteColor(i), spanGaps: true });
    });
    if (!tables.length) continue;
    const joined = tables.length > 1 ? uPlot.join(tables) : tables[0];
    const box = h("div.plot-box", { dataset: { plot: sig.id } });
    box.hidden = !chooser.shown(sig);
    plotsEl.append(box);
    const u = timePlot(box, { title: sig.title, yLabel: sig.yLabel, xLabel: "time since start [s]", syncKey: "compare", link, series, data: joined });
    plots.push(u);
  }
  if (!plots.length) plotsEl.append(h("p.muted", "None of these runs has stored samples."));
  plotsEl.dataset.plots = String(plots.length);
  function onResize() { fitWidth(plots); }
  addEventListener("resize", onResize);
  requestAnimationFrame(onResize);
  return () => { removeEventListener("resize", onResize); for (const u of plots) u.destroy(); };
}
