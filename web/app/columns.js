// Column metadata (name, unit, label, joint, side, ...) from GET /api/v1/columns: the one
// table the live, run-detail and compare views label their plots from. Nothing here
// lists record columns; unknown columns fall back to their own name without a unit.
import * as api from "./api.js";

let cache = null;
let armsCache = null;

/** The arm presets (GET /api/v1/arms): [{name, joints: [{name, theta_min, theta_max,
 * theta0, current_max, f_form, kinematics}], tool}], fetched once. */
export async function loadArms() {
  if (!armsCache) {
    armsCache = api.get("arms").then((r) => r.arms || []).catch((e) => { armsCache = null; throw e; });
  }
  return armsCache;
}

/** joint name -> {theta_min, theta_max, theta0, ...} over every arm preset (the first
 * arm that has a joint of that name wins). */
export async function jointLimits() {
  const out = new Map();
  for (const a of await loadArms().catch(() => [])) for (const j of a.joints) if (!out.has(j.name)) out.set(j.name, j);
  return out;
}

/** Metadata of every known trial column — the columns of every arm preset's joints, in
 * the seed's order first — fetched once: Map name -> meta. */
export async function loadMeta() {
  if (!cache) {
    cache = (async () => {
      const arms = await loadArms().catch(() => [{ name: "seed" }]);
      const lists = await Promise.all(arms.map((a) => api.get("columns", { arm: a.name })));
      const all = new Map();
      for (const r of lists) for (const m of r.columns || []) if (!all.has(m.name)) all.set(m.name, m);
      // another arm's joints go next to the same quantity's (θ elbow after θ pitch), not last
      const rank = new Map();
      for (const m of all.values()) { const q = m.quantity || m.name; if (!rank.has(q)) rank.set(q, rank.size); }
      const sorted = [...all.values()].map((m, i) => [rank.get(m.quantity || m.name), i, m]).sort((a, b) => a[0] - b[0] || a[1] - b[1]);
      return new Map(sorted.map(([, , m]) => [m.name, m]));
    })().catch((e) => { cache = null; throw e; });
  }
  return cache;
}

/** Metadata of one run's stored columns (its own order). */
export async function runMeta(id) {
  const r = await api.get(`runs/${id}/columns`);
  return new Map((r.columns || []).map((m) => [m.name, m]));
}

/** The metadata of ``name`` or a neutral fallback. */
export function metaOf(meta, name) {
  return (meta && meta.get(name)) || { name, unit: "", label: name.replace(/_/g, " "), symbol: name,
    joint: null, side: null, quantity: null, description: "", kind: "other", display_unit: "", display_scale: 1 };
}

/** "θ [°]" — an axis label with the unit as displayed. */
export function axisLabel(symbol, unit) { return unit ? `${symbol} [${unit}]` : symbol; }

export const X_LABEL = "time [s]";

// null (a gap) stays a gap; NaN propagates as usual
const diff = (a, b) => (a == null || b == null ? null : a - b);
const sum = (a, b) => (a == null || b == null ? null : a + b);
const PLOTTED = new Set(["signal", "timing", "other"]);
const sideRank = (s) => (s === "leader" ? 0 : s === "follower" ? 1 : 2);

/**
 * Plot groups for a list of columns: one plot per (quantity, joint), leader and follower
 * overlaid, plus derived tracking error (θf − θl) and τ̂e,l + τ̂e,f where both sides exist.
 * Flags and counters become groups that are off by default (``hidden: true``).
 * @returns [{id, title, yLabel, scale, hidden, series: [{label, col | needs+derive, side, dash}]}]
 */
export function plotGroups(columns, meta) {
  const have = new Set(columns);
  const groups = new Map();
  for (const c of columns) {
    if (c === "t" || c === "step") continue;
    const m = metaOf(meta, c);
    const q = m.quantity || c;
    const id = `${q}${m.joint ? `-${m.joint}` : ""}`;
    if (!groups.has(id)) {
      // dimensionless columns still say what they count
      const unit = m.display_unit || m.unit || (m.kind === "flag" ? "0/1" : m.kind === "counter" ? "count" : "");
      groups.set(id, {
        id, quantity: q, joint: m.joint,
        title: `${m.description || m.label}${m.joint ? ` · ${m.joint}` : ""}`,
        yLabel: axisLabel(m.quantity ? m.symbol : m.label, unit), unit,
        scale: m.display_scale && m.display_scale !== 1 ? ((s) => (v) => v * s)(m.display_scale) : null,
        // not plotted by default: flags/counters, and what the table does not mark primary
        hidden: !PLOTTED.has(m.kind) || m.primary === false, series: [],
      });
    }
    const g = groups.get(id);
    const label = m.side || (m.joint ? m.label : m.label);
    g.series.push({ label, col: c, side: m.side ?? g.series.length + 2 });
  }
  for (const g of groups.values()) g.series.sort((a, b) => sideRank(a.side) - sideRank(b.side));
  const out = [];
  // derived signals right after the groups they come from
  const error = { id: "error", quantity: "error", title: "tracking error θf − θl · derived", series: [] };
  for (const g of groups.values()) {
    out.push(g);
    const l = g.series.find((s) => s.side === "leader"), f = g.series.find((s) => s.side === "follower");
    if (!l || !f || !have.has(l.col) || !have.has(f.col)) continue;
    if (g.quantity === "theta") {
      error.yLabel = axisLabel("θf − θl", g.unit); error.scale = g.scale;
      error.series.push({ label: g.joint || "error", needs: [l.col, f.col], derive: (c) => Array.from(c[f.col], (v, i) => diff(v, c[l.col][i])), side: error.series.length + 2 });
    }
    if (g.quantity === "tau_e") {
      g.title += ", sum derived";
      g.series.push({ label: "τ̂e,l + τ̂e,f", needs: [l.col, f.col], derive: (c) => Array.from(c[l.col], (v, i) => sum(v, c[f.col][i])), side: 2, dash: [4, 3] });
    }
  }
  if (error.series.length) {
    const at = out.map((g) => g.quantity).lastIndexOf("theta");
    out.splice(at + 1, 0, error);
  }
  return out;
}

/** The signal chooser's choice for a view, remembered per user in localStorage. */
export function chosenSignals(user, view) {
  try {
    const v = JSON.parse(localStorage.getItem(storageKey(user, view)) || "null");
    return v && typeof v === "object" ? v : {};
  } catch { return {}; }
}

export function storeSignals(user, view, choice) {
  try { localStorage.setItem(storageKey(user, view), JSON.stringify(choice)); } catch { /* private mode */ }
}

function storageKey(user, view) {
  const who = user && (user.name ?? user.id ?? user.token_id) ? String(user.name ?? user.id ?? user.token_id) : "anonymous";
  return `encbilat.signals.${who}.${view}`;
}

/**
 * A "Signals" chooser: one checkbox per plot group; calls onChange(choice) where
 * choice = {groupId: shown?}. Groups not in the stored choice use their default.
 */
export function signalChooser(h, groups, user, view, onChange) {
  const choice = chosenSignals(user, view);
  const shown = (g) => (g.id in choice ? !!choice[g.id] : !g.hidden);
  const boxes = groups.map((g) => h("label.chooser-item", h("input", {
    type: "checkbox", checked: shown(g), dataset: { group: g.id },
    on: { change: (e) => { choice[g.id] = e.target.checked; storeSignals(user, view, choice); onChange(g.id, e.target.checked); } },
  }), ` ${g.title}`));
  const el = h("details.signal-chooser", { dataset: { view } }, h("summary", "Signals…"), h("div.chooser-list", boxes));
  return { el, shown };
}
