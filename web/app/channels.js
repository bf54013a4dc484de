// Plot groups for a run's record columns (shared by the run detail and compare pages).

/** The seed's tracking bounds, only for the seed's joints (other joints have none). */
const TRACKING_REFS = { yaw: { ref: "±1°", bound: 1 }, pitch: { ref: "±2°", bound: 2 } };

/** A metric row per joint: its max tracking error, with the seed's bound where it has one. */
export function trackingRef(joint) {
  const r = TRACKING_REFS[joint];
  return { key: `tracking_error_max_deg.${joint}`, label: `max tracking error, ${joint}`, unit: "°",
    ref: r ? r.ref : "—", ok: r ? (v) => Math.abs(v) <= r.bound : null };
}

/** The joints named by metrics (their per-joint tracking error), in their order. */
export function jointsOf(metrics) {
  const t = metrics && metrics.tracking_error_max_deg;
  return t && typeof t === "object" ? Object.keys(t) : [];
}

/** Reference rows for runs' metrics: one tracking row per joint present (the seed's ±1° /
 * ±2° only on yaw / pitch), then the run-wide ones. */
export function references(...metrics) {
  const joints = [];
  for (const m of metrics) for (const j of jointsOf(m)) if (!joints.includes(j)) joints.push(j);
  return [...(joints.length ? joints : ["yaw", "pitch"]).map(trackingRef), ...RUN_REFERENCES];
}

/** Run-wide reference values shown next to a run's metrics. */
const RUN_REFERENCES = [
  { key: "free_tau_f_max_nm", label: "max |τ̂e,f| in free motion", unit: "Nm", ref: "≤ 0.2 Nm", ok: (v) => Math.abs(v) <= 0.2 },
  { key: "quantization_error_max_a", label: "current quantization error", unit: "A", ref: "~1e-14 A", ok: (v) => Math.abs(v) <= 1e-12 },
  { key: "compute_ms_mean.leader", label: "compute per step, leader (mean)", unit: "ms", ref: "+1.9 ms (seed PC)", ok: (v) => v <= 1.9 },
  { key: "compute_ms_mean.follower", label: "compute per step, follower (mean)", unit: "ms", ref: "+1.9 ms (seed PC)", ok: (v) => v <= 1.9 },
];

/** The seed arm's reference rows (yaw ±1°, pitch ±2° and the run-wide ones). */
export const REFERENCES = references();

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

// Plot groups come from the column metadata table (columns.js), not from a list here.
export { plotGroups } from "./columns.js";

/** NaN -> null, optional scaling, as a plain array for uPlot. */
export function toPlot(arr, scale) {
  const out = new Array(arr.length);
  for (let i = 0; i < arr.length; i++) {
    const v = arr[i];
    out[i] = v == null || Number.isNaN(v) ? null : scale ? scale(v) : v;
  }
  return out;
}
