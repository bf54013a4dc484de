// Small DOM and formatting helpers (no framework).

/** h("div.cls#id", {attrs, on: {click}}, ...children) -> Element */
export function h(tag, attrs = {}, ...children) {
  const m = /^([a-z0-9-]+)?((?:[.#][\w-]+)*)$/i.exec(tag);
  const el = document.createElement((m && m[1]) || "div");
  if (m && m[2]) {
    for (const part of m[2].match(/[.#][\w-]+/g)) {
      if (part[0] === ".") el.classList.add(part.slice(1)); else el.id = part.slice(1);
    }
  }
  if (attrs && (typeof attrs !== "object" || attrs instanceof Node || Array.isArray(attrs))) {
    children.unshift(attrs);
    attrs = {};
  }
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "on") for (const [ev, fn] of Object.entries(v)) el.addEventListener(ev, fn);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (k === "text") el.textContent = v;
    else if (k === "html") el.innerHTML = v;
    else if (k in el && typeof v !== "string") el[k] = v;
    else el.setAttribute(k, v === true ? "" : v);
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const c of children.flat(Infinity)) {
    if (c === undefined || c === null || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
}

export function clear(el) { while (el.firstChild) el.firstChild.remove(); return el; }

/** Number formatting that keeps lab values readable (1.2e-14, 0.0312, 1234). */
export function fmt(v, digits = 4) {
  if (v === null || v === undefined || v === "") return "—";
  if (typeof v === "boolean") return v ? "yes" : "no";
  if (typeof v !== "number") return String(v);
  if (!Number.isFinite(v)) return String(v);
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e5 || a < 1e-3) return v.toExponential(2);
  return Number(v.toPrecision(digits)).toString();
}

export function fmtTime(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return String(iso);
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
}

export const deg = (rad) => (rad * 180) / Math.PI;

let toastTimer = null;
/** Show a short message in the corner (kind: "info" | "error" | "ok"). */
export function toast(msg, kind = "info") {
  const el = document.getElementById("toast");
  if (!el) return;
  el.textContent = msg;
  el.dataset.kind = kind;
  el.classList.add("show");
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => el.classList.remove("show"), kind === "error" ? 8000 : 3500);
}

/** A status pill: <span class="pill" data-state=...>text</span>. */
export function pill(state, text = state) {
  return h("span.pill", { dataset: { state: String(state ?? "unknown") } }, text ?? "—");
}

/** Parse "#/runs/12?x=1" -> {parts: ["runs", "12"], query: URLSearchParams} */
export function parseHash(hash = location.hash) {
  const s = hash.replace(/^#\/?/, "");
  const [path, qs] = s.split("?");
  return { parts: path.split("/").filter(Boolean), query: new URLSearchParams(qs || "") };
}

/** A labelled form field. */
export function field(label, input, hint) {
  const id = input.id || `f-${Math.random().toString(36).slice(2, 9)}`;
  input.id = id;
  return h("div.field", h("label", { for: id }, label), input, hint ? h("small.hint", hint) : null);
}

export function select(name, options, value) {
  const el = h("select", { name });
  for (const o of options) {
    const opt = typeof o === "object" ? o : { value: o, label: o };
    el.append(h("option", { value: opt.value, selected: String(opt.value) === String(value) }, opt.label));
  }
  return el;
}

/** A run's outcome (issue 10's shared contract), falling back to its status. */
export const outcomeOf = (r) => (r && (r.outcome || r.status)) || "unknown";

/** mm:ss (or h:mm:ss) of a duration in seconds. */
export function clock(sec) {
  if (!Number.isFinite(sec) || sec < 0) return "—";
  const s = Math.round(sec), hh = Math.floor(s / 3600), mm = Math.floor((s % 3600) / 60), ss = s % 60;
  const p = (n) => String(n).padStart(2, "0");
  return hh ? `${hh}:${p(mm)}:${p(ss)}` : `${mm}:${p(ss)}`;
}

/**
 * Disable a control the user's role cannot use, with a tooltip that says why
 * (role ranks: viewer < operator < admin).
 */
export function requireRole(el, user, role, what) {
  const rank = { viewer: 0, operator: 1, admin: 2 };
  const ok = user && (rank[user.role] ?? -1) >= rank[role];
  if (!ok && el) {
    el.disabled = true;
    const why = `${what || "This control"} needs the ${role} role; you are ${user ? user.role : "not logged in"}`;
    el.title = why;
    el.dataset.disabledReason = why;
    el.setAttribute("aria-disabled", "true");
  }
  return !!ok;
}

/**
 * A button's immediate answer to a click that waits for the server: it shows the
 * click was taken ("Stopping…", `data-pending`, `aria-busy`, disabled) in the same
 * frame, and its own label again once `work()` settles (the caller then shows the
 * confirmed state). Returns work()'s promise.
 */
export async function pending(btn, text, work) {
  if (!btn) return work();
  const label = btn.textContent, wasDisabled = btn.disabled;
  btn.dataset.pending = "true";
  btn.setAttribute("aria-busy", "true");
  btn.disabled = true;
  btn.textContent = text;
  try {
    return await work();
  } finally {
    delete btn.dataset.pending;
    btn.removeAttribute("aria-busy");
    if (btn.textContent === text) btn.textContent = label;
    btn.disabled = wasDisabled;
  }
}
