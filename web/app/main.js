// Console entry: login, hash routing, the top bar (safety pill, E-STOP), live feed.
import * as api from "./api.js";
import * as feed from "./feed.js";
import { setSafetyState } from "./safety.js";
import { h, clear, toast, parseHash, pending, requireRole } from "./util.js";

const PAGES = {
  live: () => import("./live.js"),
  runs: () => import("./runs.js"),
  run: () => import("./run.js"),
  compare: () => import("./compare.js"),
  keys: () => import("./keys.js"),
  models: () => import("./models.js"),
  sweeps: () => import("./sweeps.js"),
  tokens: () => import("./tokens.js"),
};

const main = document.getElementById("main");
export const session = { user: null };
let cleanup = null;
let renderSeq = 0;

const setSafety = setSafetyState;

function showLogin(message) {
  if (cleanup) { cleanup(); cleanup = null; }
  feed.stop();
  session.user = null;
  document.body.classList.add("logged-out");
  document.getElementById("who").textContent = "";
  document.getElementById("logout").hidden = true;
  setSafety("unknown");
  const input = h("input", { type: "password", name: "token", autocomplete: "current-password",
    placeholder: "ebt_…", required: true, spellcheck: "false", "aria-label": "API token" });
  const err = h("p.error#login-error", { role: "alert" }, message || "");
  const form = h("form.login#login-form", {
    on: {
      submit: async (e) => {
        e.preventDefault();
        err.textContent = "";
        try {
          await api.login(input.value.trim());
          input.value = "";
          await boot();
        } catch (ex) {
          err.textContent = ex.status === 429 ? `too many attempts: ${ex.message}` : ex.message;
        }
      },
    },
  },
  h("h1", "encbilat lab console"),
  h("p.muted", "Encrypted four-channel bilateral teleoperation. Log in with an API token (",
    h("code", "encbilat token create --role operator"), ")."),
  h("input", { type: "text", name: "username", autocomplete: "username", value: "api-token", hidden: true, readonly: true }),
  h("label", { for: "login-token" }, "Token"),
  Object.assign(input, { id: "login-token" }),
  h("button.btn.btn-primary", { type: "submit" }, "Log in"),
  err);
  clear(main).append(form);
  input.focus();
}

async function route() {
  if (!session.user) return;
  const seq = ++renderSeq;
  const { parts, query } = parseHash();
  let name = parts[0] || "live";
  if (name === "runs" && parts[1]) name = "run";
  const loader = PAGES[name];
  for (const a of document.querySelectorAll("#nav a")) {
    const active = a.dataset.page === (name === "run" ? "runs" : name);
    a.classList.toggle("active", active);
    if (active) a.setAttribute("aria-current", "page"); else a.removeAttribute("aria-current");
  }
  if (cleanup) { try { cleanup(); } catch (e) { console.error(e); } cleanup = null; }
  if (!loader) {
    clear(main).append(h("section.card", h("h2", "Not found"), h("p", `No page "${name}".`)));
    return;
  }
  clear(main).append(h("p.muted.loading", "Loading…"));
  try {
    const mod = await loader();
    if (seq !== renderSeq) return;
    clear(main);
    main.dataset.page = name;
    const c = await mod.render(main, { parts, query, session });
    if (seq !== renderSeq) { if (typeof c === "function") c(); return; }
    cleanup = typeof c === "function" ? c : null;
  } catch (e) {
    if (seq !== renderSeq) return;
    if (e.status === 401) return;
    console.error(e);
    clear(main).append(h("section.card.error-card", h("h2", "Could not load this page"), h("p", e.message || String(e))));
  }
}

async function boot() {
  let who;
  try {
    who = await api.me();
  } catch (e) {
    showLogin(e.status === 401 ? "" : e.message);
    return;
  }
  session.user = who;
  document.body.classList.remove("logged-out");
  document.getElementById("who").textContent = `${who.name ?? "?"} · ${who.role ?? "?"}`;
  document.getElementById("logout").hidden = false;
  applyRole(who);
  feed.start();
  api.safety().then((s) => setSafety(s.safety ?? s.state)).catch(() => {});
  await route();
}

/** Who may press what: the E-STOP and operator controls need the operator role (see
 * docs/server.md, "Who may e-stop"); a viewer sees them disabled with the reason. */
function applyRole(who) {
  const btn = document.getElementById("estop");
  btn.disabled = false;
  btn.removeAttribute("aria-disabled");
  delete btn.dataset.disabledReason;
  btn.title = "Emergency stop: zero current on the arms, every trial holds (keyboard: Ctrl+Shift+E)";
  requireRole(btn, who, "operator", "The E-STOP");
  const adminOnly = document.querySelector("#nav a[data-page=tokens]");
  if (adminOnly) adminOnly.hidden = who.role !== "admin";
}

/** The E-STOP toast: which trials, in which state, what to do next. */
export function estopText(r, active) {
  const ids = (r && r.stopped_runs) || [];
  if (!ids.length) return "E-STOP engaged: no trial was running. New trials wait until you resume.";
  const rt = active && active.kind === "realtime" ? active.run_id : null;
  const parts = ids.map((id) => (id === rt
    ? `trial ${id} e-stopped: currents zero; resume or stop`
    : `trial ${id} stopped by the e-stop (its record so far is kept)`));
  return `${parts.join("; ")}. New trials wait until you resume.`;
}

async function doEstop() {
  const btn = document.getElementById("estop");
  if (btn.dataset.disabledReason) { toast(btn.dataset.disabledReason, "error"); return; }
  const active = feed.last && feed.last.active;
  try {
    // shown pending in the click's own frame; the toast confirms what the server did
    const r = await pending(btn, "E-STOP…", () => api.estop());
    setSafety(r.safety || "estop");
    toast(estopText(r, active), "error");
  } catch (e) {
    toast(`E-STOP failed: ${e.message}`, "error");
  } finally {
    if (session.user) applyRole(session.user);
  }
}

feed.subscribe((msg) => { if (msg && msg.safety) setSafety(msg.safety); });
api.setUnauthorizedHandler(() => showLogin("Your session ended; log in again."));
document.getElementById("estop").addEventListener("click", doEstop);
document.addEventListener("keydown", (e) => {
  if (e.ctrlKey && e.shiftKey && (e.key === "E" || e.key === "e")) { e.preventDefault(); doEstop(); }
});
document.getElementById("logout").addEventListener("click", async () => {
  await api.logout().catch(() => {});
  showLogin("Logged out.");
});
addEventListener("hashchange", route);
boot();
