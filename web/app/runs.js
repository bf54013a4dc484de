// Runs page: filterable, sortable, paged table; select 2-4 runs to compare.
import * as api from "./api.js";
import { GROUPS } from "./live.js";
import { flatten, jointsOf } from "./channels.js";
import { clear, field, fmt, fmtTime, h, outcomeOf, pill, select } from "./util.js";

const DEFAULT_PAGE = 25;
let PAGE = DEFAULT_PAGE;
const STATUSES = ["", "queued", "running", "completed", "stopped", "failed", "aborted", "cancelled"];
const OUTCOMES = ["", "completed", "completed_with_faults", "estopped", "degraded", "stopped", "failed", "aborted", "queued", "running", "cancelled"];
// Sorting is done by the server (GET /runs?sort=), so it covers every page, not just this one.
const state = { filters: {}, offset: 0, sort: { key: "id", dir: -1 }, selected: new Set() };

const BASE_COLUMNS = [
  { key: "id", label: "ID", num: true },
  { key: "created", label: "created", fmt: fmtTime },
  { key: "scenario", label: "scenario" },
  { key: "kind", label: "kind" },
  { key: "mode", label: "mode" },
  { key: "group", label: "group" },
  { key: "period_s", label: "T (ms)", num: true, fmt: (v) => fmt(v * 1000) },
  { key: "duration_s", label: "dur (s)", num: true, fmt: (v) => fmt(v) },
  { key: "outcome", label: "outcome", cell: (r) => pill(outcomeOf(r)) },
];
const TAGS = { key: "tags", label: "tags", nosort: true, cell: (r) => (r.tags || []).map((t) => h("span.tag", t)) };

/** One "max err <joint>" column per joint the listed runs have (the seed's yaw, pitch
 * when none says). */
export function errorColumns(runs) {
  const joints = [];
  for (const r of runs) for (const j of jointsOf(r.metrics)) if (!joints.includes(j)) joints.push(j);
  return (joints.length ? joints : ["yaw", "pitch"]).map((j) => ({
    key: `metrics.tracking_error_max_deg.${j}`, label: `max err ${j} (°)`, num: true,
    get: (r) => r.metrics?.tracking_error_max_deg?.[j], fmt: (v) => fmt(v, 3),
  }));
}

export async function render(main, { query } = {}) {
  // #/runs?limit=N sets the page size (1–500)
  const lim = Number(query && query.get("limit"));
  PAGE = Number.isInteger(lim) && lim >= 1 && lim <= 500 ? lim : DEFAULT_PAGE;
  const f = state.filters;
  const scenarioSel = select("scenario", [""], f.scenario || "");
  const form = h("form.filters#run-filters", { on: { submit: (e) => { e.preventDefault(); readFilters(); state.offset = 0; load(); } } },
    field("Search notes", h("input", { name: "q", type: "search", value: f.q || "", placeholder: "text in notes" })),
    field("Scenario", scenarioSel),
    field("Mode", select("mode", ["", "encrypted", "plain"], f.mode || "")),
    field("Group", select("group", ["", ...GROUPS.map((g) => g.value)], f.group || "")),
    field("Outcome", select("outcome", OUTCOMES, f.outcome || "")),
    field("Kind", select("kind", ["", "batch", "realtime"], f.kind || "")),
    field("Status", select("status", STATUSES, f.status || "")),
    field("Tag", h("input", { name: "tag", value: f.tag || "", placeholder: "tag" })),
    field("From", h("input", { name: "since", type: "date", value: f.since || "" })),
    field("To", h("input", { name: "until", type: "date", value: f.until || "" })),
    h("div.actions", h("button.btn.btn-primary", { type: "submit" }, "Apply"),
      h("button.btn", { type: "button", on: { click: () => { state.filters = {}; state.offset = 0; form.reset(); for (const el of form.elements) if (el.name) el.value = ""; load(); } } }, "Reset")));
  for (const el of form.querySelectorAll("select")) el.addEventListener("change", () => { readFilters(); state.offset = 0; load(); });

  const table = h("table.data#runs-table");
  const pager = h("div.pager#runs-pager");
  const compareBtn = h("button.btn.btn-primary#compare-selected", { type: "button", disabled: true, on: { click: () => { location.hash = `#/compare?ids=${[...state.selected].join(",")}`; } } }, "Compare selected");
  const selInfo = h("span.muted#selection-info");
  // any stored metric can be the sort key (the list is learnt from the runs seen)
  const metricSel = h("select#sort-metric", { "aria-label": "sort by metric" }, h("option", { value: "" }, "sort by metric…"));
  const knownMetrics = new Set();
  metricSel.addEventListener("change", () => {
    if (!metricSel.value) return;
    state.sort = { key: `metrics.${metricSel.value}`, dir: -1 }; state.offset = 0; load();
  });
  main.append(h("section.card",
    h("div.card-head", h("h2", "Runs"), h("div.actions", metricSel, selInfo, compareBtn)),
    form, h("div.table-wrap", table), pager));

  api.scenarios().then((r) => {
    for (const s of api.listOf(r).items) {
      const n = typeof s === "string" ? s : s.name;
      scenarioSel.append(h("option", { value: n, selected: n === f.scenario }, n));
    }
  }).catch(() => {});

  function readFilters() {
    const out = {};
    for (const el of form.elements) if (el.name && el.value) out[el.name] = el.value;
    state.filters = out;
  }

  function updateSelection() {
    const n = state.selected.size;
    compareBtn.disabled = n < 2 || n > 4;
    selInfo.textContent = n ? `${n} selected (2–4 to compare)` : "select 2–4 runs to compare";
  }

  let rows = [];
  let COLUMNS = [...BASE_COLUMNS, ...errorColumns([]), TAGS];
  function draw() {
    COLUMNS = [...BASE_COLUMNS, ...errorColumns(rows), TAGS];
    const { key, dir } = state.sort;
    const head = h("tr", h("th", h("span.sr-only", "select")), COLUMNS.map((c) => {
      const active = c.key === key;
      if (c.nosort) return h("th", c.label);
      return h("th", { class: c.num ? "num" : "", "aria-sort": active ? (dir > 0 ? "ascending" : "descending") : "none" },
        h("button.sort", { type: "button", dataset: { sort: c.key }, on: { click: () => { state.sort = { key: c.key, dir: active ? -dir : (c.num ? -1 : 1) }; state.offset = 0; load(); } } },
          c.label, active ? (dir > 0 ? " ▲" : " ▼") : ""));
    }));
    const extraSort = !COLUMNS.some((c) => c.key === key) ? h("caption.muted#sort-info", `sorted by ${key} ${dir > 0 ? "▲" : "▼"}`) : null;
    const body = rows.map((r) => h("tr", { dataset: { runId: r.id } },
      h("td", h("input", { type: "checkbox", "aria-label": `select run ${r.id}`, checked: state.selected.has(r.id),
        on: { change: (e) => { if (e.target.checked) state.selected.add(r.id); else state.selected.delete(r.id); updateSelection(); } } })),
      COLUMNS.map((c) => {
        const v = (c.get || ((x) => x[c.key]))(r);
        const content = c.cell ? c.cell(r) : c.key === "id" ? h("a", { href: `#/runs/${r.id}` }, String(r.id)) : c.fmt ? c.fmt(v) : v ?? "—";
        return h("td", { class: c.num ? "num" : "" }, content);
      })));
    clear(table).append(extraSort || "", h("thead", head), h("tbody", body.length ? body : h("tr", h("td.muted", { colspan: COLUMNS.length + 1 }, "No runs match."))));
    updateSelection();
  }

  async function load() {
    const q = { ...state.filters, limit: PAGE, offset: state.offset, sort: `${state.sort.dir < 0 ? "-" : ""}${state.sort.key}` };
    if (q.since) q.since = `${q.since}T00:00:00`;
    if (q.until) q.until = `${q.until}T23:59:59`;
    try {
      const r = await api.listRuns(q);
      const { items, total } = api.listOf(r, "runs");
      rows = items;
      for (const r of rows) for (const [k, v] of Object.entries(flatten(r.metrics || {}))) {
        if (typeof v === "number" && !knownMetrics.has(k)) { knownMetrics.add(k); metricSel.append(h("option", { value: k }, k)); }
      }
      draw();
      const page = Math.floor(state.offset / PAGE) + 1, pages = Math.max(1, Math.ceil(total / PAGE));
      clear(pager).append(
        h("button.btn", { type: "button", disabled: state.offset === 0, on: { click: () => { state.offset = Math.max(0, state.offset - PAGE); load(); } } }, "‹ Prev"),
        h("span.muted", ` page ${page} of ${pages} · ${total} runs `),
        h("button.btn", { type: "button", disabled: state.offset + PAGE >= total, on: { click: () => { state.offset += PAGE; load(); } } }, "Next ›"));
    } catch (e) {
      clear(table).append(h("tbody", h("tr", h("td.error#runs-error", e.message))));
    }
  }
  await load();
  const timer = setInterval(() => { if (rows.some((r) => r.status === "running" || r.status === "queued")) load(); }, 2000);
  return () => clearInterval(timer);
}
