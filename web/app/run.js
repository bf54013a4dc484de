// Run detail: metadata, config, metrics vs the seed's references, linked interactive
// plots of every channel (+ derived signals), events timeline, CSV of the visible
// window, tags and notes.
import * as api from "./api.js";
import { flatten, getPath, plotGroups, references, toPlot } from "./channels.js";
import { runMeta, signalChooser } from "./columns.js";
import { isInsecure } from "./live.js";
import { LinkedX, fitWidth, timePlot } from "./plots.js";
import { replayCard } from "./replay.js";
import { sideColor } from "./sides.js";
import { clear, fmt, fmtTime, h, outcomeOf, pill, requireRole, toast } from "./util.js";

const MAX_POINTS = 4000;

export { sideColor };

export async function render(main, { parts, session }) {
  const id = Number(parts[1]);
  const run = await api.getRun(id);
  const period = run.period_s || run.config?.period_s || 0;
  // events: one per (step, kind, node, detail) — both nodes and the server may report
  // the same thing — in time order, each saying which node logged it
  const seen = new Set();
  const events = (run.events || []).map((e) => ({ ...e, t: e.t ?? (e.step != null && period ? e.step * period : null) }))
    .filter((e) => { const k = JSON.stringify([e.step, e.kind, e.node ?? e.detail?.node, e.detail]); if (seen.has(k)) return false; seen.add(k); return true; })
    .sort((a, b) => (a.t ?? Infinity) - (b.t ?? Infinity) || (a.id ?? 0) - (b.id ?? 0));

  const meta = [
    ["outcome", pill(outcomeOf(run))], ["status", pill(run.status)], ["scenario", run.scenario], ["kind", run.kind], ["mode", run.mode],
    ["group", [run.group ?? "—", isInsecure(run.group) ? h("span.badge.badge-warn", "insecure") : null]],
    ["period", `${fmt((run.period_s || 0) * 1000)} ms`], ["duration", `${fmt(run.duration_s)} s`],
    ["samples", fmt(run.n_samples)], ["operator", run.operator], ["created", fmtTime(run.created)],
    ["started", fmtTime(run.started)], ["ended", fmtTime(run.ended)],
  ];
  if (run.incomplete_reason) meta.push(["incomplete", run.incomplete_reason]);
  if (run.fault_summary) meta.push(["fault", h("span.error", run.fault_summary)]);

  // ---- metrics vs references --------------------------------------------------------
  const m = run.metrics || {};
  const refs = references(m); // one tracking row per joint of this run
  const refRows = refs.map((r) => {
    const v = getPath(m, r.key);
    const has = typeof v === "number";
    return h("tr", { dataset: { ref: r.key } }, h("th", r.label), h("td.num", has ? `${fmt(v)} ${r.unit}` : "—"), h("td.muted", r.ref),
      h("td", has && r.ok ? pill(r.ok(v) ? "ok" : "warn", r.ok(v) ? "within" : "outside") : ""));
  });
  const flat = flatten(m);
  const refKeys = new Set(refs.map((r) => r.key));
  const otherRows = Object.entries(flat).filter(([k]) => !refKeys.has(k)).map(([k, v]) => h("tr", h("th", k), h("td.num", fmt(v))));

  // ---- tags and notes ---------------------------------------------------------------
  const tagsIn = h("input#run-tags", { value: (run.tags || []).join(", "), placeholder: "tag1, tag2", "aria-label": "tags (comma separated)" });
  const notesIn = h("textarea#run-notes", { rows: 3, "aria-label": "notes" }, run.notes || "");
  const annot = h("form.annot#annot-form", { on: { submit: async (e) => {
    e.preventDefault();
    const tags = tagsIn.value.split(/[,\s]+/).map((t) => t.trim()).filter(Boolean);
    try {
      const r = await api.patchRun(id, { tags, notes: notesIn.value });
      tagsIn.value = (r.tags || []).join(", ");
      toast("tags and notes saved", "ok");
    } catch (ex) { toast(`could not save: ${ex.message}`, "error"); }
  } } },
  h("label", { for: "run-tags" }, "Tags"), tagsIn, h("label", { for: "run-notes" }, "Notes"), notesIn,
  h("div.actions", h("button.btn.btn-primary#annot-save", { type: "submit" }, "Save")));
  if (!requireRole(annot.querySelector("#annot-save"), session && session.user, "operator", "Saving tags and notes")) {
    tagsIn.readOnly = true; notesIn.readOnly = true;
  }

  // ---- layout ----------------------------------------------------------------------
  const plotsEl = h("div.plots.plots-wide#run-plots", { dataset: { points: "0" } });
  const csvLink = h("a.btn#csv-download", { href: api.samplesUrl(id, { format: "csv" }), download: `run-${id}.csv` }, "Download CSV (visible window)");
  const parquetLink = h("a.btn#parquet-download", { href: api.samplesUrl(id, { format: "parquet" }), download: `run-${id}.parquet`,
    title: "Parquet with the run's config, outcome and units (pandas, polars, MATLAB)" }, "Parquet (visible window)");
  const windowInfo = h("span.muted#window-info", "full run");
  const npzLink = h("a.btn", { href: api.samplesUrl(id, { format: "npz" }), download: `run-${id}.npz` }, "NPZ (all)");
  const pngBtn = h("button.btn#png-export", { type: "button", on: { click: () => exportPngs() } }, "Save plots as PNG");
  const resetBtn = h("button.btn", { type: "button", on: { click: () => link.apply(null, tMin, tMax) } }, "Reset zoom");
  const timeline = h("ol.timeline#events");
  const chooserSlot = h("div#run-chooser");
  const link = new LinkedX();
  const plots = [];
  // archived runs only: a running one is watched live
  const replay = run.n_samples && !["queued", "running"].includes(run.status) ? replayCard(h, id, { plots, link }) : null;
  main.append(
    h("div.page-head", h("h1", `Run ${id}`, " ", pill(outcomeOf(run))), h("div.actions", h("a.btn", { href: "#/runs" }, "‹ Runs"),
      h("a.btn", { href: `#/compare?ids=${id}` }, "Compare with…"))),
    h("div.detail-grid",
      h("section.card", h("h2", "Metadata"), h("dl.meta", meta.map(([k, v]) => [h("dt", k), h("dd", v)]))),
      h("section.card", h("h2", "Metrics vs the seed"), h("table.compact#ref-metrics",
        h("thead", h("tr", h("th", "metric"), h("th.num", "this run"), h("th", "seed"), h("th", ""))), h("tbody", refRows)),
        otherRows.length ? h("details", h("summary", `all metrics (${otherRows.length} more)`), h("table.compact#all-metrics", h("tbody", otherRows))) : null),
      h("section.card", h("h2", "Tags & notes"), annot,
        h("details", h("summary", "configuration"), h("pre.config", JSON.stringify(run.config, null, 2))))),
    h("section.card",
      h("div.card-head", h("h2", "Signals ", h("small.muted", "drag to zoom · wheel zooms · shift-drag pans · double-click resets")),
        h("div.actions", windowInfo, resetBtn, csvLink, parquetLink, npzLink, pngBtn)),
      chooserSlot, plotsEl),
    replay ? replay.el : null,
    h("section.card", h("h2", `Events (${events.length})`), timeline));

  for (const e of events) {
    const bad = /fault|estop|reject|fail/.test(e.kind);
    const node = e.node ?? (e.detail && typeof e.detail === "object" ? e.detail.node : null);
    timeline.append(h("li", { class: bad ? "bad" : "" }, h("span.t", e.t != null ? `${fmt(e.t)} s` : "—"), " ",
      pill(bad ? "estop" : e.kind === "resume" || e.kind === "resynced" ? "normal" : "warn", e.kind),
      node ? h("span.muted", ` ${node} `) : " ",
      e.detail ? h("code", " ", JSON.stringify(e.detail)) : null));
  }
  if (!events.length) timeline.append(h("li.muted", "No events (faults, safe holds, rotations) in this run."));

  // ---- plots ------------------------------------------------------------------------
  let tMin = 0, tMax = 0;
  function setWindow(min, max) {
    const full = Math.abs(min - tMin) < 1e-9 && Math.abs(max - tMax) < 1e-9;
    csvLink.href = full ? api.samplesUrl(id, { format: "csv" }) : api.samplesUrl(id, { format: "csv", t0: min, t1: max });
    csvLink.dataset.t0 = String(min); csvLink.dataset.t1 = String(max);
    parquetLink.href = full ? api.samplesUrl(id, { format: "parquet" }) : api.samplesUrl(id, { format: "parquet", t0: min, t1: max });
    windowInfo.textContent = full ? "full run" : `window ${fmt(min)}–${fmt(max)} s`;
  }
  link.onChange(setWindow);

  const n = run.n_samples || 0;
  if (!n) {
    plotsEl.append(h("p.muted", run.status === "running" || run.status === "queued" ? "The run has no stored samples yet." : "This run has no samples."));
  } else {
    const every = Math.max(1, Math.ceil(n / MAX_POINTS));
    const [s, meta] = await Promise.all([api.samples(id, { every }), runMeta(id).catch(() => null)]);
    const t = toPlot(s.cols.t);
    tMin = t[0] ?? 0; tMax = t[t.length - 1] ?? 0;
    setWindow(tMin, tMax);
    const empty = [];
    const groups = [];
    for (const g of plotGroups(s.columns, meta)) {
      // channels without a single number (e.g. δ in plain mode) are listed, not drawn
      const keep = g.series.map((ser) => ({ ser, y: toPlot(ser.col ? s.cols[ser.col] : ser.derive(s.cols), g.scale) }))
        .filter(({ ser, y }) => (y.some((v) => v != null) ? true : (empty.push(ser.col || ser.label), false)));
      if (keep.length) groups.push({ g, keep });
    }
    const chooser = signalChooser(h, groups.map(({ g }) => g), session && session.user, "run", (gid, on) => {
      const box = plotsEl.querySelector(`[data-plot="${gid}"]`);
      if (box) { box.hidden = !on; if (on) requestAnimationFrame(onResize); }
    });
    chooserSlot.append(chooser.el);
    for (const { g, keep } of groups) {
      const box = h("div.plot-box", { dataset: { plot: g.id } });
      box.hidden = !chooser.shown(g);
      plotsEl.append(box);
      const u = timePlot(box, {
        title: g.title, yLabel: g.yLabel, syncKey: `run-${id}`, link,
        markers: () => events.filter((e) => e.t != null),
        series: keep.map(({ ser }) => ({ label: ser.label, color: sideColor(ser.side), dash: ser.dash })),
        data: [t, ...keep.map(({ y }) => y)],
      });
      u.over.addEventListener("dblclick", () => link.apply(null, tMin, tMax));
      plots.push(u);
    }
    if (empty.length) plotsEl.after(h("p.muted.small#empty-channels", `No data (NaN) in: ${empty.join(", ")}`));
    plotsEl.dataset.points = String(t.length);
    plotsEl.dataset.every = String(every);
  }
  // LinkedX.apply(null, ...) sets every plot (no source to skip).
  function onResize() { fitWidth(plots); }
  addEventListener("resize", onResize);
  requestAnimationFrame(onResize);

  function exportPngs() {
    for (const u of plots) {
      const c = u.ctx.canvas;
      const a = h("a", { href: c.toDataURL("image/png"), download: `run-${id}-${u.root.parentElement.dataset.plot}.png` });
      document.body.append(a); a.click(); a.remove();
    }
  }

  return () => {
    removeEventListener("resize", onResize);
    if (replay) replay.destroy();
    for (const u of plots) u.destroy();
  };
}
