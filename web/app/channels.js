// Plot groups for a run's record columns (shared by the run detail and compare pages).
import { deg } from "./util.js";

/** Seed reference values shown next to a run's metrics. */
export const REFERENCES = [
  { key: "tracking_error_max_deg.yaw", label: "max tracking error, yaw", unit: "°", ref: "±1°", ok: (v) => Math.abs(v) <= 1 },
  { key: "tracking_error_max_deg.pitch", label: "max tracking error, pitch", unit: "°", ref: "±2°", ok: (v) => Math.abs(v) <= 2 },
  { key: "free_tau_f_max_nm", label: "max |τ̂e,f| in free motion", unit: "Nm", ref: "≤ 0.2 Nm", ok: (v) => Math.abs(v) <= 0.2 },
  { key: "quantization_error_max_a", label: "current quantization error", unit: "A", ref: "~1e-14 A", ok: (v) => Math.abs(v) <= 1e-12 },
  { key: "compute_ms_mean.leader", label: "compute per step, leader (mean)", unit: "ms", ref: "+1.9 ms (seed PC)", ok: (v) => v <= 1.9 },
  { key: "compute_ms_mean.follower", label: "compute per step, follower (mean)", unit: "ms", ref: "+1.9 ms (seed PC)", ok: (v) => v <= 1.9 },
];

export function getPath(obj, path) {
  return path.split(".").reduce((o, k) => (o && typeof o === "object" ? o[k] : undefined), obj);
}

export function flatten(obj, prefix = "", out = {}) {
  for (const [k, v] of Object.entries(obj || {})) {
    if (v && typeof v === "object" && !Array.isArray(v)) flatten(v, `${prefix}${k}.`, out);
    else out[`${prefix}${k}`] = v;
  }
  return out;
}

/**
 * Plot groups: [{id, title, series: [{label, col | derive(cols), side}], scale}]
 * Only series whose columns exist are kept; remaining numeric columns get a plot each.
 */
export function plotGroups(columns) {
  const have = new Set(columns);
  const both = (a, b) => have.has(a) && have.has(b);
  const groups = [];
  const add = (g) => { g.series = g.series.filter((s) => (s.col ? have.has(s.col) : s.needs.every((c) => have.has(c)))); if (g.series.length) groups.push(g); };
  for (const ax of ["yaw", "pitch"]) {
    add({ id: `theta-${ax}`, title: `θ ${ax} (°)`, scale: deg, series: [
      { label: "θl", col: `theta_l_${ax}`, side: "leader" }, { label: "θf", col: `theta_f_${ax}`, side: "follower" }] });
  }
  add({ id: "error", title: "tracking error θf − θl (°) — derived", scale: deg, series: [
    { label: "yaw", needs: ["theta_l_yaw", "theta_f_yaw"], derive: (c) => c.theta_f_yaw.map((v, i) => v - c.theta_l_yaw[i]), side: 2 },
    { label: "pitch", needs: ["theta_l_pitch", "theta_f_pitch"], derive: (c) => c.theta_f_pitch.map((v, i) => v - c.theta_l_pitch[i]), side: 3 }] });
  for (const ax of ["yaw", "pitch"]) {
    add({ id: `tau-${ax}`, title: `τ̂e ${ax} (Nm), sum derived`, series: [
      { label: "τ̂e,l", col: `tau_l_${ax}`, side: "leader" }, { label: "τ̂e,f", col: `tau_f_${ax}`, side: "follower" },
      { label: "τ̂e,l + τ̂e,f", needs: [`tau_l_${ax}`, `tau_f_${ax}`], derive: (c) => c[`tau_l_${ax}`].map((v, i) => v + c[`tau_f_${ax}`][i]), side: 2, dash: [4, 3] }] });
  }
  add({ id: "current", title: "currents (A)", series: [
    { label: "il yaw", col: "i_l_yaw", side: "leader" }, { label: "if yaw", col: "i_f_yaw", side: "follower" },
    { label: "il pitch", col: "i_l_pitch", side: "leader", dash: [4, 3] }, { label: "if pitch", col: "i_f_pitch", side: "follower", dash: [4, 3] }] });
  add({ id: "delta", title: "current quantization error δ (A)", series: [
    { label: "δl yaw", col: "delta_l_yaw", side: "leader" }, { label: "δf yaw", col: "delta_f_yaw", side: "follower" },
    { label: "δl pitch", col: "delta_l_pitch", side: "leader", dash: [4, 3] }, { label: "δf pitch", col: "delta_f_pitch", side: "follower", dash: [4, 3] }] });
  add({ id: "compute", title: "compute per step (ms)", series: [
    { label: "leader", col: "compute_ms_l", side: "leader" }, { label: "follower", col: "compute_ms_f", side: "follower" }] });
  const used = new Set(["t", "step"]);
  for (const g of groups) for (const s of g.series) (s.col ? [s.col] : s.needs).forEach((c) => used.add(c));
  // Remaining columns: leader/follower pairs (x_l_ax with x_f_ax) share a plot.
  const rest = columns.filter((c) => !used.has(c));
  const byKey = new Map();
  for (const c of rest) {
    const m = /^(.*?)_(l|f)(_(yaw|pitch))?$/.exec(c);
    const key = m ? `${m[1]}${m[3] || ""}` : c;
    if (!byKey.has(key)) byKey.set(key, []);
    byKey.get(key).push({ c, side: m ? (m[2] === "l" ? "leader" : "follower") : null });
  }
  let k = 0;
  for (const [key, list] of byKey) {
    groups.push({ id: `extra-${k++}`, title: key.replace(/_/g, " "), series: list.map((x, j) => ({ label: x.side ?? x.c, col: x.c, side: x.side ?? j + 2 })) });
  }
  return groups;
}

/** NaN -> null, optional scaling, as a plain array for uPlot. */
export function toPlot(arr, scale) {
  const out = new Array(arr.length);
  for (let i = 0; i < arr.length; i++) {
    const v = arr[i];
    out[i] = v == null || Number.isNaN(v) ? null : scale ? scale(v) : v;
  }
  return out;
}
