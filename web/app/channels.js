// Plot groups for a run's record columns (shared by the run detail and compare pages).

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
