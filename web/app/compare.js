// Compare 2-4 runs: signals overlaid (aligned at each run's start), metrics side by side.
import * as api from "./api.js";
import { REFERENCES, getPath, toPlot } from "./channels.js";
import { LinkedX, fitWidth, paletteColor, timePlot, uPlot } from "./plots.js";
import { clear, deg, fmt, h, pill } from "./util.js";

const MAX_POINTS = 2000;
const SIGNALS = [
  { id: "theta-f-yaw", title: "θf yaw (°)", get: (c) => c.theta_f_yaw, scale: deg },
  { id: "theta-f-pitch", title: "θf pitch (°)", get: (c) => c.theta_f_pitch, scale: deg },
  { id: "err-yaw", title: "tracking error yaw (°)", get: (c) => c.theta_f_yaw && c.theta_l_yaw && c.theta_f_yaw.map((v, i) => v - c.theta_l_yaw[i]), scale: deg },
  { id: "err-pitch", title: "tracking error pitch (°)", get: (c) => c.theta_f_pitch && c.theta_l_pitch && c.theta_f_pitch.map((v, i) => v - c.theta_l_pitch[i]), scale: deg },
  { id: "tau-f-yaw", title: "τ̂e,f yaw (Nm)", get: (c) => c.tau_f_yaw },
  { id: "tau-f-pitch", title: "τ̂e,f pitch (Nm)", get: (c) => c.tau_f_pitch },
  { id: "compute-l", title: "compute leader (ms)", get: (c) => c.compute_ms_l },
  { id: "compute-f", title: "compute follower (ms)", get: (c) => c.compute_ms_f },
];

async function picker(main) {
  const r = await api.listRuns({ limit: 50 });
  const { items } = api.listOf(r, "runs");
  const chosen = new Set();
  const go = h("button.btn.btn-primary#compare-go", { type: "button", disabled: true, on: { click: () => { location.hash = `#/compare?ids=${[...chosen].join(",")}`; } } }, "Compare");
  const list = h("ul.pick", items.map((run) => h("li", h("label",
    h("input", { type: "checkbox", on: { change: (e) => { if (e.target.checked) chosen.add(run.id); else chosen.delete(run.id); go.disabled = chosen.size < 2 || chosen.size > 4; } } }),
    ` run ${run.id} · ${run.scenario} · ${run.mode} · ${run.group} `, pill(run.status)))));
  main.append(h("section.card", h("h2", "Compare runs"), h("p.muted", "Choose 2–4 runs."), list, h("div.actions", go)));
}

export async function render(main, { query }) {
  const ids = (query.get("ids") || "").split(",").map(Number).filter((x) => Number.isInteger(x) && x > 0);
  if (ids.length < 2) { await picker(main); return undefined; }
  const cmp = await api.compare(ids);
  const runs = cmp.runs || [];
  const metrics = cmp.metrics || {};

  // ---- metrics side by side ---------------------------------------------------------
  const refByKey = Object.fromEntries(REFERENCES.map((r) => [r.key, r]));
  const keys = Object.keys(metrics).sort((a, b) => (refByKey[b] ? 1 : 0) - (refByKey[a] ? 1 : 0) || a.localeCompare(b));
  const table = h("table.data.compact#compare-metrics",
    h("thead", h("tr", h("th", "metric"), h("th", "seed"), runs.map((r, i) => h("th.num", { style: `border-bottom: 3px solid ${paletteColor(i)}` }, h("a", { href: `#/runs/${r.id}` }, `run ${r.id}`))))),
    h("tbody",
      h("tr", h("th", "scenario / mode / group"), h("td"), runs.map((r) => h("td.num", `${r.scenario} · ${r.mode} · ${r.group}`))),
      h("tr", h("th", "period (ms)"), h("td"), runs.map((r) => h("td.num", fmt((r.period_s || 0) * 1000)))),
      h("tr", h("th", "status"), h("td"), runs.map((r) => h("td.num", pill(r.status)))),
      keys.map((k) => h("tr", h("th", refByKey[k]?.label ?? k), h("td.muted", refByKey[k]?.ref ?? ""), (metrics[k] || []).map((v) => h("td.num", fmt(v)))))));

  const plotsEl = h("div.plots#compare-plots", { dataset: { runs: String(runs.length) } });
  main.append(
    h("div.page-head", h("h1", `Compare runs ${ids.join(", ")}`), h("div.actions", h("a.btn", { href: "#/runs" }, "‹ Runs"))),
    h("section.card", h("h2", "Metrics"), h("div.table-wrap", table)),
    h("section.card", h("h2", "Signals ", h("small.muted", "aligned at each run's start")), plotsEl));

  // ---- overlaid signals --------------------------------------------------------------
  const data = await Promise.all(runs.map(async (r) => {
    const full = await api.getRun(r.id);
    const n = full.n_samples || 0;
    if (!n) return null;
    return api.samples(r.id, { every: Math.max(1, Math.ceil(n / MAX_POINTS)) });
  }));
  const link = new LinkedX();
  const plots = [];
  for (const sig of SIGNALS) {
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
    plotsEl.append(box);
    const u = timePlot(box, { title: sig.title, height: 160, xLabel: "t − t₀ (s)", syncKey: "compare", link, series, data: joined });
    plots.push(u);
  }
  if (!plots.length) plotsEl.append(h("p.muted", "None of these runs has stored samples."));
  plotsEl.dataset.plots = String(plots.length);
  const onResize = () => fitWidth(plots);
  addEventListener("resize", onResize);
  requestAnimationFrame(onResize);
  return () => { removeEventListener("resize", onResize); for (const u of plots) u.destroy(); };
}
