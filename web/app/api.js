// REST + WebSocket access to the lab server (/api/v1). One place for every URL.
//
// Auth: the console logs in with a token (POST /api/v1/auth/login), the server sets an
// HttpOnly SameSite=Strict session cookie and returns a CSRF value that every
// mutating request sends as the X-CSRF-Token header. The CSRF value lives only in
// memory (and is refetched from GET /api/v1/auth/me after a reload).

export const API = "/api/v1";
export const CSRF_HEADER = "X-CSRF-Token";

let csrf = null;
let onUnauthorized = () => {};

/** Error carrying the HTTP status and the server's message. */
export class ApiError extends Error {
  constructor(status, message, body) {
    super(message);
    this.status = status;
    this.body = body;
  }
}

export function setUnauthorizedHandler(fn) { onUnauthorized = fn; }
export function setCsrf(value) { csrf = value || null; }

function detailText(body, status) {
  if (!body) return `HTTP ${status}`;
  if (typeof body === "string") return body;
  if (body.message) return body.message;
  const d = body.detail;
  if (typeof d === "string") return d;
  if (Array.isArray(d)) return d.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ");
  return `HTTP ${status}`;
}

/** fetch() JSON from the API; throws ApiError with the server's detail on failure. */
export async function request(method, path, { body, query, raw = false, keepalive = false } = {}) {
  let url = path.startsWith("/") ? path : `${API}/${path}`;
  if (query) {
    const qs = new URLSearchParams();
    for (const [k, v] of Object.entries(query)) {
      if (v !== undefined && v !== null && v !== "") qs.set(k, String(v));
    }
    const s = qs.toString();
    if (s) url += (url.includes("?") ? "&" : "?") + s;
  }
  const headers = { Accept: raw ? "*/*" : "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (method !== "GET" && method !== "HEAD" && csrf) headers[CSRF_HEADER] = csrf;
  const resp = await fetch(url, {
    method, headers, credentials: "same-origin", keepalive,
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  if (raw && resp.ok) return resp;
  const type = resp.headers.get("content-type") || "";
  const data = type.includes("json") ? await resp.json().catch(() => null) : await resp.text();
  if (!resp.ok) {
    if (resp.status === 401 && !path.includes("auth/")) onUnauthorized();
    throw new ApiError(resp.status, detailText(data, resp.status), data);
  }
  return data;
}

export const get = (p, query) => request("GET", p, { query });
export const post = (p, body) => request("POST", p, { body: body ?? {} });
export const patch = (p, body) => request("PATCH", p, { body });
export const put = (p, body) => request("PUT", p, { body });

// -- auth ---------------------------------------------------------------------------
export async function login(token) {
  const r = await request("POST", "auth/login", { body: { token } });
  setCsrf(r && (r.csrf_token || r.csrf));
  return r;
}
export async function me() {
  const r = await request("GET", "auth/me");
  setCsrf(r && (r.csrf_token || r.csrf));
  return r;
}
export async function logout() {
  try { await request("POST", "auth/logout", { body: {} }); } finally { setCsrf(null); }
}

// -- resources ------------------------------------------------------------------------
/** Normalize a list response: a bare array or {items|runs|models|keys|..., total}. */
export function listOf(r, ...keys) {
  if (Array.isArray(r)) return { items: r, total: r.length };
  for (const k of [...keys, "items", "results", "data"]) {
    if (r && Array.isArray(r[k])) return { items: r[k], total: r.total ?? r.count ?? r[k].length };
  }
  return { items: [], total: 0 };
}

export const scenarios = () => get("scenarios");
export const status = () => get("status");
export const health = () => get("health");
export const listRuns = (q) => get("runs", q);
export const getRun = (id) => get(`runs/${id}`);
export const createRun = (body) => post("runs", body);
export const preflight = (q) => get("preflight", q);
export const stopRun = (id) => post(`runs/${id}/stop`);
export const patchRun = (id, body) => patch(`runs/${id}`, body);
export const compare = (ids) => get("compare", { ids: ids.join(",") });
export const keys = () => get("keys");
export const keyHistory = () => get("keys/history");
export const keyRotations = () => get("keys/rotations");
export const rotateKeys = (node) => post("keys/rotate", { node });
export const openReplay = (id) => post(`runs/${id}/replay`);
export const replayState = (rid) => get(`replays/${rid}`);
export const seekReplay = (rid, at) => put(`replays/${rid}/cursor`, at);
export const closeReplay = (rid, keepalive = false) => request("DELETE", `replays/${rid}`, { keepalive });
export const sceneState = () => get("scene");
export const estop = () => post("safety/estop");
export const resume = () => post("safety/resume");
export const safety = () => get("safety");
export const models = () => get("models");
export const identRuns = () => get("models/identification-runs");
export const setDefaultModel = (id) => post(`models/${id}/default`);
export const clearDefaultModel = () => request("DELETE", "models/default");

/** URL of a run's samples in a format ("json", "csv", "npz") and time window. */
export function samplesUrl(id, { format = "json", t0, t1, every, columns } = {}) {
  const qs = new URLSearchParams({ format });
  if (t0 !== undefined && t0 !== null) qs.set("t0", String(t0));
  if (t1 !== undefined && t1 !== null) qs.set("t1", String(t1));
  if (every) qs.set("every", String(every));
  if (columns) qs.set("columns", columns.join(","));
  return `${API}/runs/${id}/samples?${qs}`;
}

/**
 * A run's samples as {columns: [...], cols: {name: Float64Array}, n}.
 * Accepts the shapes {columns, data: rows[]}, {columns, rows}, {data|samples: {col: []}}.
 */
export async function samples(id, opts = {}) {
  const r = await request("GET", samplesUrl(id, opts));
  return normalizeSamples(r);
}

export function normalizeSamples(r) {
  let columns = r && r.columns;
  let rows = r && (Array.isArray(r.data) ? r.data : Array.isArray(r.rows) ? r.rows : null);
  const cols = {};
  if (columns && rows) {
    columns.forEach((c, j) => {
      const a = new Float64Array(rows.length);
      for (let i = 0; i < rows.length; i++) {
        const v = rows[i][j];
        a[i] = v === null || v === undefined ? NaN : v;
      }
      cols[c] = a;
    });
    return { columns, cols, n: rows.length };
  }
  const obj = (r && (r.samples || (r.data && !Array.isArray(r.data) ? r.data : null) || r.columns_data)) || null;
  if (obj && typeof obj === "object") {
    columns = columns && !Array.isArray(columns[0]) ? columns : Object.keys(obj);
    let n = 0;
    for (const c of columns) {
      cols[c] = Float64Array.from(obj[c] || [], (v) => (v === null ? NaN : v));
      n = Math.max(n, cols[c].length);
    }
    return { columns, cols, n };
  }
  return { columns: [], cols: {}, n: 0 };
}

/** The live WebSocket URL (same origin; the session cookie authenticates it). */
export function liveUrl() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  return `${proto}//${location.host}${API}/live`;
}
