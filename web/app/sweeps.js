// Sweeps: the list (#/sweeps) and one sweep's results (#/sweeps/<id>): a sortable table
// of points x metrics, a plot of a chosen metric against a chosen swept field with one
// line per value of a second field; clicking a point opens its run.
import * as api from "./api.js";
import { fitWidth, paletteColor, uPlot } from "./plots.js";
import { clear, fmt, fmtTime, h, pill, select, toast } from "./util.js";

const POLL_MS = 1500;
// the yaw's tracking error, else any joint's (another arm), else the compute time
const PREFERRED = [/^tracking_error_max_deg\.yaw$/, /^tracking_error_max_deg\./, /^compute_ms_mean\.leader$/];
const state = { sort: { key: "index", dir: 1 }, plot: {} };

const listSweeps = (q) => api.get("sweeps", q);
const getSweep = (id) => api.get(`sweeps/${id}`);
const cancelSweep = (id, stopRunning) => api.request("DELETE", `sweeps/${id}`, { query: { stop_running: stopRunning || undefined } });

const outcomeOf = (p) => p.outcome || p.status;
const pct = (f) => `${Math.round((f || 0) * 100)}%`;

function progressBar(sw) {
  return h("div.sweep-progress", h("progress", { max: 1, value: sw.progress || 0, "aria-label": `sweep ${sw.id} progress` }),
    h("span.muted", ` ${pct(sw.progress)} · ${Object.entries(sw.counts || {}).map(([k, v]) => `${v} ${k}`).join(", ") || "no points"}`));
}

async function renderList(main) {
  const table = h("table.data#sweeps-table");
  main.append(h("section.card", h("div.card-head", h("h2", "Sweeps"),
    h("p.muted", "Create sweeps with ", h("code", "encbilat sweep"), ", ", h("code", "Lab.sweep()"), " or POST /api/v1/sweeps.")),
  h("div.table-wrap", table)));
  let items = [];
  async function load() {
    try {
      items = api.listOf(await listSweeps({ limit: 100 })).items;
    } catch (e) {
      clear(table).append(h("tbody", h("tr", h("td.error", e.message))));
      return;
    }
    const head = h("tr", ["ID", "created", "name", "fields", "points", "status", "progress", "outcomes"].map((t) => h("th", t)));
    const rows = items.map((s) => h("tr", { dataset: { sweepId: s.id } },
      h("td.num", h("a", { href: `#/sweeps/${s.id}` }, String(s.id))), h("td", fmtTime(s.created)), h("td", s.name || "—"),
      h("td", s.fields.join(" × ")), h("td.num", String(s.n_points)), h("td", pill(s.status)), h("td", progressBar(s)),
      h("td", Object.entries(s.outcomes || {}).map(([k, v]) => h("span.tag", `${v} ${k}`)))));
    clear(table).append(h("thead", head), h("tbody", rows.length ? rows : h("tr", h("td.muted", { colspan: 8 }, "No sweeps yet."))));
  }
  await load();
  const timer = setInterval(() => { if (items.some((s) => s.status === "running")) load(); }, POLL_MS);
  return () => clearInterval(timer);
}

function isNum(v) { return typeof v === "number" && Number.isFinite(v); }

function cmp(x, y) {
  if (x == null && y == null) return 0;
  if (x == null) return 1;
  if (y == null) return -1;
  if (typeof x === "number" && typeof y === "number") return x - y;
  return String(x).localeCompare(String(y), undefined, { numeric: true });
}

/** uPlot data for metric vs xField, one series per value of lineField (mean over the rest). */
export function plotData(points, metric, xField, lineField) {
  const done = points.filter((p) => isNum(p.metrics?.[metric]));
  const xsRaw = [...new Set(points.map((p) => p.point[xField]))].sort(cmp);
  const numericX = xsRaw.every(isNum);
  const xs = numericX ? xsRaw : xsRaw.map((_, i) => i);
  const lines = lineField ? [...new Set(points.map((p) => p.point[lineField]))].sort(cmp) : [null];
  const series = lines.map((lv) => xsRaw.map((xv) => {
    const ys = done.filter((p) => p.point[xField] === xv && (lineField ? p.point[lineField] === lv : true)).map((p) => p.metrics[metric]);
    return ys.length ? ys.reduce((a, b) => a + b, 0) / ys.length : null;
  }));
  return { xs, xLabels: xsRaw, numericX, lines, data: [xs, ...series], n: done.length };
}

const css = (name, fallback) => getComputedStyle(document.documentElement).getPropertyValue(name).trim() || fallback;

/** Metric vs a swept field: markers joined by lines; categorical x (e.g. group) by index. */
function xyPlot(el, { title, xLabel, yLabel, pd, labels }) {
  const axis = (label) => ({ label, stroke: css("--fg-muted", "#666"), grid: { stroke: css("--grid", "#8883"), width: 1 },
    ticks: { stroke: css("--grid", "#8883"), width: 1 }, font: "11px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif" });
  const xAxis = axis(xLabel);
  if (!pd.numericX) {
    xAxis.splits = () => pd.xs;
    xAxis.values = (u, ticks) => ticks.map((t) => String(pd.xLabels[t] ?? ""));
  }
  const value = (u, v) => (v == null ? "—" : fmt(v));
  const opts = {
    title, width: Math.max(300, el.clientWidth || 600), height: 280,
    scales: { x: { time: false, range: (u, min, max) => (min === max ? [min - 1, max + 1] : [min - (max - min) * 0.05, max + (max - min) * 0.05]) } },
    axes: [xAxis, { ...axis(yLabel), size: 60 }],
    series: [{ label: xLabel, value: (u, v) => (v == null ? "—" : pd.numericX ? fmt(v) : String(pd.xLabels[v] ?? v)) },
      ...labels.map((label, i) => ({ label, stroke: paletteColor(i), width: 1.5, spanGaps: true, value,
        points: { show: true, size: 7, fill: paletteColor(i), stroke: paletteColor(i) } }))],
    cursor: { drag: { x: true, y: false, setScale: true } },
  };
  const u = new uPlot(opts, pd.data, el);
  el.classList.add("plot");
  el.uplot = u; // for tests and the devtools console
  u.root.setAttribute("role", "img");
  u.root.setAttribute("aria-label", title);
  return u;
}

async function renderSweep(main, id) {
  let sw = await getSweep(id);
  const fields = sw.fields;
  const head = h("div.page-head", h("h1#sweep-title", `Sweep ${sw.id}${sw.name ? ` · ${sw.name}` : ""}`),
    h("div.actions", h("a.btn", { href: "#/sweeps" }, "‹ Sweeps")));
  const status = h("div#sweep-status");
  const cancelBtn = h("button.btn#sweep-cancel", { type: "button", on: { click: () => doCancel(false) } }, "Cancel points not yet run");
  const stopBtn = h("button.btn.btn-danger#sweep-stop", { type: "button", on: { click: () => doCancel(true) } }, "Cancel and stop running");
  const table = h("table.data#sweep-table");
  const metricSel = h("select#sweep-metric", { name: "metric", "aria-label": "metric" });
  const xSel = select("x", fields, state.plot.x && fields.includes(state.plot.x) ? state.plot.x : fields[fields.length > 1 && fields.includes("period_s") ? fields.indexOf("period_s") : 0]);
  xSel.id = "sweep-x";
  xSel.setAttribute("aria-label", "swept field on the x axis");
  const lineSel = h("select#sweep-lines", { name: "lines", "aria-label": "one line per value of" });
  const plotBox = h("div.plot-box#sweep-plot", { dataset: { plot: "sweep" } });
  const plotNote = h("p.muted#sweep-plot-note");
  main.append(head,
    h("section.card", h("div.card-head", h("h2", "Progress"), h("div.actions", cancelBtn, stopBtn)), status),
    h("section.card", h("h2", "Metric vs swept field"),
      h("div.filters", h("div.field", h("label", { for: "sweep-metric" }, "Metric"), metricSel),
        h("div.field", h("label", { for: "sweep-x" }, "x: swept field"), xSel),
        h("div.field", h("label", { for: "sweep-lines" }, "one line per"), lineSel)),
      plotBox, plotNote),
    h("section.card", h("h2", "Points ", h("small.muted", "click a row to open its run")), h("div.table-wrap", table)));

  async function doCancel(stopRunning) {
    try {
      const r = await cancelSweep(id, stopRunning);
      toast(`sweep ${id}: ${r.cancelled_runs.length} points cancelled${r.stopping_runs.length ? `, ${r.stopping_runs.length} stopping` : ""}`, "ok");
      await refresh();
    } catch (e) {
      toast(`cancel failed: ${e.message}`, "error");
    }
  }

  function fillSelectors() {
    const numericMetrics = sw.metric_columns.filter((m) => sw.points.some((p) => isNum(p.metrics[m])));
    const want = state.plot.metric && numericMetrics.includes(state.plot.metric) ? state.plot.metric
      : PREFERRED.map((re) => numericMetrics.find((m) => re.test(m))).find(Boolean) || numericMetrics[0];
    if (metricSel.options.length !== numericMetrics.length) {
      clear(metricSel).append(...numericMetrics.map((m) => h("option", { value: m, selected: m === want }, m)));
    }
    const others = fields.filter((f) => f !== xSel.value);
    const lineWant = state.plot.lines !== undefined && (state.plot.lines === "" || others.includes(state.plot.lines)) ? state.plot.lines : (others[0] ?? "");
    clear(lineSel).append(h("option", { value: "", selected: lineWant === "" }, "(none)"),
      ...others.map((f) => h("option", { value: f, selected: f === lineWant }, f)));
  }

  let plot = null;
  function drawPlot() {
    const metric = metricSel.value, xf = xSel.value, lf = lineSel.value;
    state.plot = { metric, x: xf, lines: lf };
    if (plot) { plot.destroy(); plot = null; }
    clear(plotBox);
    if (!metric) { plotNote.textContent = "No numeric metrics yet: they appear as points finish."; return; }
    const pd = plotData(sw.points, metric, xf, lf);
    plot = xyPlot(plotBox, { title: `${metric} vs ${xf}`, xLabel: xf, yLabel: metric, pd,
      labels: pd.lines.map((lv) => (lf ? `${lf}=${lv}` : metric)) });
    plotBox.dataset.series = String(pd.lines.length);
    plotBox.dataset.points = String(pd.n);
    const varied = fields.filter((f) => f !== xf && f !== lf);
    plotNote.textContent = `${pd.n} of ${sw.points.length} points have ${metric}` + (varied.length ? `; each marker is the mean over ${varied.join(", ")}` : "");
  }

  function sortedPoints() {
    const { key, dir } = state.sort;
    const get = key === "index" ? (p) => p.index : key === "outcome" ? outcomeOf : key.startsWith("f:") ? (p) => p.point[key.slice(2)] : (p) => p.metrics[key.slice(2)];
    return [...sw.points].sort((a, b) => { const x = get(a), y = get(b); return x == null || y == null ? cmp(x, y) : cmp(x, y) * dir; });
  }

  function drawTable() {
    const cols = [{ key: "index", label: "#", num: true }, ...fields.map((f) => ({ key: `f:${f}`, label: f })),
      { key: "outcome", label: "outcome" }, ...sw.metric_columns.map((m) => ({ key: `m:${m}`, label: m, num: true }))];
    const { key, dir } = state.sort;
    const headRow = h("tr", cols.map((c) => {
      const active = c.key === key;
      return h("th", { class: c.num ? "num" : "", "aria-sort": active ? (dir > 0 ? "ascending" : "descending") : "none" },
        h("button.sort", { type: "button", dataset: { key: c.key }, on: { click: () => { state.sort = { key: c.key, dir: active ? -dir : 1 }; drawTable(); } } },
          c.label, active ? (dir > 0 ? " ▲" : " ▼") : ""));
    }));
    const body = sortedPoints().map((p) => h("tr.clickable", {
      dataset: { index: p.index, runId: p.run_id ?? "" }, title: p.run_id ? `open run ${p.run_id}` : "run deleted",
      on: { click: (e) => { if (p.run_id && e.target.tagName !== "A") location.hash = `#/runs/${p.run_id}`; } },
    },
    h("td.num", p.run_id ? h("a", { href: `#/runs/${p.run_id}` }, String(p.index)) : String(p.index)),
    fields.map((f) => h("td", fmt(p.point[f]))),
    h("td", pill(outcomeOf(p), p.status === "running" ? `running ${pct(p.progress)}` : outcomeOf(p))),
    sw.metric_columns.map((m) => h("td.num", fmt(p.metrics[m])))));
    clear(table).append(h("thead", headRow), h("tbody", body));
  }

  function drawStatus() {
    clear(status).append(h("p", pill(sw.status), ` ${sw.n_points} points · ${fields.join(" × ")} (${sw.combine}) · by ${sw.operator} · ${fmtTime(sw.created)}`,
      sw.cancelled ? h("span.muted", ` · cancelled by ${sw.cancelled_by}`) : ""), progressBar(sw));
    status.dataset.status = sw.status;
    const active = (sw.counts.queued || 0) + (sw.counts.running || 0) > 0;
    cancelBtn.disabled = !(sw.counts.queued > 0);
    stopBtn.disabled = !active;
  }

  function drawAll() { drawStatus(); fillSelectors(); drawTable(); drawPlot(); }
  async function refresh() { sw = await getSweep(id); drawAll(); }

  for (const sel of [metricSel, lineSel]) sel.addEventListener("change", drawPlot);
  xSel.addEventListener("change", () => { state.plot.x = xSel.value; fillSelectors(); drawPlot(); });
  drawAll();
  const onResize = () => { if (plot) fitWidth([plot]); };
  addEventListener("resize", onResize);
  requestAnimationFrame(onResize);
  const timer = setInterval(() => { if (sw.status === "running") refresh().catch(() => {}); }, POLL_MS);
  return () => { clearInterval(timer); removeEventListener("resize", onResize); if (plot) plot.destroy(); };
}

export async function render(main, { parts }) {
  const id = Number(parts[1]);
  if (parts[1] && Number.isInteger(id) && id >= 0) return renderSweep(main, id);
  return renderList(main);
}
