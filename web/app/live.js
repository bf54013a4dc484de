// Live page: 3D scene (iframe of /viser/), trial form, start/stop, safety + resume,
// key rotation, live plots fed by the WebSocket (ring buffers, rAF redraw <= 30 Hz),
// counters.
import * as api from "./api.js";
import * as feed from "./feed.js";
import { setSafetyState } from "./safety.js";
import { COLORS, fitWidth, timePlot } from "./plots.js";
import { Ring } from "./ring.js";
import { clear, deg, field, fmt, h, pill, select, toast } from "./util.js";

const FALLBACK_SCENARIOS = ["free-motion", "hard-block", "soft-block"];
export const GROUPS = [
  { value: "ffdhe2048", label: "ffdhe2048 (RFC 7919, ≈112-bit)" },
  { value: "ffdhe3072", label: "ffdhe3072 (RFC 7919, ≈128-bit)" },
  { value: "ffdhe4096", label: "ffdhe4096 (RFC 7919, ≈150-bit)" },
  { value: "safe-128", label: "safe-128 ⚠ INSECURE (seed demo)" },
  { value: "safe-64", label: "safe-64 ⚠ INSECURE (tests only)" },
];
export const isInsecure = (g) => /^safe-/.test(String(g || ""));

const CHANNELS = [
  "t", "theta_l_yaw", "theta_f_yaw", "theta_l_pitch", "theta_f_pitch",
  "tau_l_yaw", "tau_f_yaw", "tau_l_pitch", "tau_f_pitch",
  "i_l_yaw", "i_f_yaw", "i_l_pitch", "i_f_pitch", "compute_ms_l", "compute_ms_f",
];
const RING = 900; // samples kept per channel (~30 s at 30 Hz)
const FRAME_MS = 33; // redraw at most ~30 Hz

/** Pull zero or more sample dicts out of a live snapshot entry (several shapes). */
export function extractSamples(entry) {
  if (!entry || typeof entry !== "object") return [];
  const src = entry.samples ?? entry.latest_samples ?? entry.latest ?? entry.sample ?? entry.telemetry;
  if (Array.isArray(src)) return src.filter((s) => s && typeof s === "object");
  if (src && Array.isArray(src.columns) && Array.isArray(src.data)) {
    return src.data.map((row) => Object.fromEntries(src.columns.map((c, j) => [c, row[j]])));
  }
  if (src && typeof src === "object") return [src];
  if (CHANNELS.slice(1).some((c) => typeof entry[c] === "number")) return [entry];
  return [];
}

function pickRun(msg, runId) {
  if (!msg) return null;
  if (msg.active && (runId == null || msg.active.run_id === runId)) return msg.active;
  const b = msg.batch || {};
  if (runId != null && b[String(runId)]) return { run_id: runId, ...b[String(runId)] };
  const ids = Object.keys(b);
  if (ids.length) return { run_id: Number(ids[0]), ...b[ids[0]] };
  return msg.active || null;
}

export async function render(main) {
  const disposers = [];
  let currentRun = null; // id of the run this page follows
  let lastSafety = null;
  let runGroup = null; // key group of the followed run
  let seenActive = false; // the followed run was in the live state
  let lastSampleT = -Infinity;
  const ring = new Ring(RING, [...CHANNELS, "err_yaw", "err_pitch"]);

  // ---- layout --------------------------------------------------------------------
  const scene = h("iframe#scene", { src: "/viser/", title: "3D scene of the leader and follower arms", loading: "eager" });
  const plotsEl = h("div.plots#live-plots", { dataset: { samples: "0" } });
  const counters = h("dl.counters#counters");
  const runBox = h("div#active-run", h("p.muted", "No trial running."));
  const safetyBox = h("div#safety-box");
  const nodeBox = h("div.node-states#node-states", { hidden: true });
  const keysBox = h("div#keys-box", h("p.muted", "Loading keys…"));

  const scenarioSel = select("scenario", FALLBACK_SCENARIOS, "free-motion");
  const form = h("form.trial-form#trial-form", { on: { submit: (e) => { e.preventDefault(); startTrial(); } } },
    field("Scenario", scenarioSel),
    h("div.row2",
      field("Kind", select("kind", [{ value: "batch", label: "batch (lock-step)" }, { value: "realtime", label: "real-time (nodes)" }], "batch")),
      field("Mode", select("mode", ["encrypted", "plain"], "encrypted"))),
    field("Key group", select("group", GROUPS, "ffdhe2048"), "⚠ marks groups that are not secure"),
    h("div.row2",
      field("Period T (ms)", h("input", { name: "period_ms", type: "number", min: "0.5", max: "500", step: "any", value: "10" })),
      field("Duration (s)", h("input", { name: "duration_s", type: "number", min: "0.1", step: "any", value: "10" }))),
    h("p.muted#preflight", { "aria-live": "polite" }, ""),
    h("div.actions",
      h("button.btn.btn-primary#start", { type: "submit" }, "Start trial"),
      h("button.btn#stop", { type: "button", disabled: true, on: { click: () => stopTrial() } }, "Stop")));
  const groupSel = form.elements.group;
  const groupWarn = h("p.warn-text#group-warning", { hidden: true }, "Insecure demonstration group: do not use for real secrets.");
  groupSel.addEventListener("change", () => { groupWarn.hidden = !isInsecure(groupSel.value); });
  form.insertBefore(groupWarn, form.querySelector(".row2:nth-of-type(2)"));
  // Preflight (real-time only): the server's estimate of the per-period crypto cost.
  const preflightEl = form.querySelector("#preflight");
  let preflightSeq = 0;
  async function updatePreflight() {
    const f = form.elements;
    const seq = ++preflightSeq;
    if (f.kind.value !== "realtime") { preflightEl.textContent = ""; return; }
    preflightEl.textContent = "Estimating the per-period crypto cost…";
    try {
      const q = { mode: f.mode.value, period_s: Number(f.period_ms.value) / 1000 };
      if (f.mode.value === "encrypted") q.group = f.group.value;
      const e = await api.preflight(q);
      if (seq !== preflightSeq) return;
      preflightEl.textContent = e.feasible
        ? `Preflight: crypto ≈ ${e.per_period_ms.toFixed(2)} ms per ${e.period_ms} ms period — OK`
        : `Preflight: crypto ≈ ${e.per_period_ms.toFixed(2)} ms per ${e.period_ms} ms period — too slow; shortest feasible period ${(e.shortest_feasible_period_s * 1000).toFixed(1)} ms`;
      preflightEl.dataset.feasible = String(e.feasible);
    } catch (err) { if (seq === preflightSeq) preflightEl.textContent = `Preflight unavailable: ${err.message}`; }
  }
  // Debounced: choosing kind, mode, group and period in a row asks the server once.
  let preflightTimer = null;
  const schedulePreflight = () => { clearTimeout(preflightTimer); preflightTimer = setTimeout(updatePreflight, 400); };
  for (const n of ["kind", "mode", "group", "period_ms"]) form.elements[n].addEventListener("change", schedulePreflight);
  disposers.push(() => clearTimeout(preflightTimer));

  main.append(h("div.live-grid",
    h("section.card.scene-card", h("h2", "3D scene"), scene),
    h("aside.side",
      h("section.card", h("h2", "Trial"), form, runBox),
      h("section.card", h("h2", "Safety"), safetyBox, nodeBox),
      h("section.card", h("h2", "Keys"), keysBox),
      h("section.card", h("h2", "Counters"), counters)),
    h("section.card.plots-card", h("h2", "Live signals ", h("small.muted#live-info", "waiting for data")), plotsEl)));

  // scenarios from the server (keep the fallback on error)
  api.scenarios().then((r) => {
    const names = api.listOf(r, "scenarios").items.map((s) => (typeof s === "string" ? s : s.name)).filter(Boolean);
    if (names.length) {
      const cur = scenarioSel.value;
      clear(scenarioSel);
      for (const n of names) scenarioSel.append(h("option", { value: n, selected: n === cur }, n));
    }
  }).catch(() => {});

  // ---- plots ---------------------------------------------------------------------
  const L = COLORS.leader(), F = COLORS.follower(), T3 = COLORS.third(), T4 = COLORS.fourth();
  const defs = [
    { id: "theta-yaw", title: "θ yaw (°)", cols: ["theta_l_yaw", "theta_f_yaw"], labels: ["θl", "θf"], colors: [L, F], scale: deg },
    { id: "theta-pitch", title: "θ pitch (°)", cols: ["theta_l_pitch", "theta_f_pitch"], labels: ["θl", "θf"], colors: [L, F], scale: deg },
    { id: "error", title: "tracking error θf − θl (°)", cols: ["err_yaw", "err_pitch"], labels: ["yaw", "pitch"], colors: [T3, T4], scale: deg },
    { id: "tau-yaw", title: "τ̂e yaw (Nm)", cols: ["tau_l_yaw", "tau_f_yaw"], labels: ["τ̂e,l", "τ̂e,f"], colors: [L, F] },
    { id: "tau-pitch", title: "τ̂e pitch (Nm)", cols: ["tau_l_pitch", "tau_f_pitch"], labels: ["τ̂e,l", "τ̂e,f"], colors: [L, F] },
    { id: "current", title: "currents (A)", cols: ["i_l_yaw", "i_f_yaw", "i_l_pitch", "i_f_pitch"], labels: ["il yaw", "if yaw", "il pitch", "if pitch"], colors: [L, F, L, F], dash: [undefined, undefined, [4, 3], [4, 3]] },
    { id: "compute", title: "compute per step (ms)", cols: ["compute_ms_l", "compute_ms_f"], labels: ["leader", "follower"], colors: [L, F] },
  ];
  const plots = [];
  for (const d of defs) {
    const box = h("div.plot-box", { dataset: { plot: d.id } });
    plotsEl.append(box);
    const u = timePlot(box, {
      title: d.title, live: true, height: 130,
      series: d.cols.map((c, i) => ({ label: d.labels[i], color: d.colors[i], dash: d.dash && d.dash[i] })),
    });
    plots.push({ u, d });
  }
  const onResize = () => fitWidth(plots.map((p) => p.u));
  addEventListener("resize", onResize);
  disposers.push(() => removeEventListener("resize", onResize));
  requestAnimationFrame(onResize);

  let dirty = false, lastDraw = 0, raf = 0;
  function frame(now) {
    raf = requestAnimationFrame(frame);
    if (!dirty || now - lastDraw < FRAME_MS) return;
    dirty = false; lastDraw = now;
    const [t] = ring.view(["t"]);
    for (const { u, d } of plots) {
      const ys = ring.view(d.cols).map((arr) => (d.scale ? arr.map((v) => (v == null ? null : d.scale(v))) : arr.slice()));
      u.setData([t.slice(), ...ys]);
    }
    plotsEl.dataset.samples = String(ring.total);
    document.getElementById("live-info").textContent = `${ring.count} samples shown · ${ring.total} received · run ${currentRun ?? "—"}`;
  }
  raf = requestAnimationFrame(frame);
  disposers.push(() => cancelAnimationFrame(raf));

  function ingest(s, serverTime) {
    const t = typeof s.t === "number" ? s.t : serverTime;
    if (typeof t !== "number" || t <= lastSampleT) return;
    lastSampleT = t;
    const row = { ...s, t };
    if (typeof s.theta_l_yaw === "number" && typeof s.theta_f_yaw === "number") row.err_yaw = s.theta_f_yaw - s.theta_l_yaw;
    if (typeof s.theta_l_pitch === "number" && typeof s.theta_f_pitch === "number") row.err_pitch = s.theta_f_pitch - s.theta_l_pitch;
    ring.push(row);
    dirty = true;
  }

  // ---- live feed ------------------------------------------------------------------
  function onLive(msg) {
    renderSafety(msg.safety);
    const entry = pickRun(msg, currentRun);
    if (entry && entry.run_id != null && currentRun == null) follow(entry.run_id);
    if (entry && (currentRun == null || entry.run_id === currentRun)) {
      seenActive = true;
      for (const s of extractSamples(entry)) ingest(s, msg.server_time);
      renderRun(entry);
      renderCounters(entry.counters ?? entry);
      if (entry.epoch_l != null || entry.epoch_f != null || entry.keys) renderLiveKeys(entry);
    } else if (currentRun != null && seenActive) {
      // the followed run left the live state: show its stored final status
      seenActive = false;
      const id = currentRun;
      api.getRun(id).then((r) => { if (currentRun === id) renderRun({ run_id: id, status: r.status, progress: r.progress }); }).catch(() => {});
    }
  }

  function follow(id) {
    if (currentRun === id) return;
    currentRun = id;
    runGroup = null;
    ring.clear(); lastSampleT = -Infinity; dirty = true;
    if (id != null) api.getRun(id).then((r) => { if (currentRun === id) runGroup = r.group; }).catch(() => {});
  }

  function renderRun(e) {
    const p = typeof e.progress === "number" ? e.progress : null;
    // real-time nodes report their safety inside the active state (estop / safe_hold)
    const nodeSafety = e.safety && e.safety !== "running" && e.safety !== "normal" ? e.safety : null;
    const st = nodeSafety || e.status || (e.kind === "realtime" ? "running" : "");
    const running = ["running", "queued", "hold", "safe_hold", "estop"].includes(st) || (e.kind === "realtime" && !st);
    clear(runBox).append(
      h("div.run-line", h("a", { href: `#/runs/${e.run_id}` }, `run ${e.run_id}`), " ", pill(st || "unknown", st || "—"),
        p !== null ? h("progress", { max: 1, value: p, "aria-label": "progress" }) : null,
        p !== null ? h("span.muted", ` ${(p * 100).toFixed(0)} %`) : null));
    document.getElementById("stop").disabled = !running;
  }

  function renderCounters(e) {
    const c = e.counters || {};
    const val = (k) => e[k] ?? c[k];
    const rows = [];
    for (const [name, label] of [["deadline_misses", "deadline misses"], ["stale_inputs", "stale inputs"]]) {
      const l = val(`${name}_l`), f = val(`${name}_f`);
      if (l != null || f != null) rows.push([`${label} · leader`, l ?? 0], [`${label} · follower`, f ?? 0]);
      else rows.push([label, val(name) ?? 0]);
    }
    const rejected = {};
    for (const [k, side] of [["rejected", ""], ["rejected_packets", ""], ["rejected_l", " · leader"], ["rejected_f", " · follower"]]) {
      const r = val(k);
      if (r && typeof r === "object") for (const [reason, n] of Object.entries(r)) rejected[`rejected: ${reason}${side}`] = n;
      else if (typeof r === "number") rejected[`rejected packets${side}`] = r;
    }
    const accepted = [];
    for (const [k, side] of [["link_l", "leader"], ["link_f", "follower"]]) {
      const link = val(k);
      if (!link || typeof link !== "object") continue;
      for (const [reason, n] of Object.entries(link)) {
        if (reason === "accepted") accepted.push([`packets accepted · ${side}`, n]);
        else rejected[`rejected: ${reason} · ${side}`] = n;
      }
    }
    if (!Object.keys(rejected).length) rejected["rejected packets"] = 0;
    rows.push(...accepted, ...Object.entries(rejected));
    clear(counters);
    for (const [k, v] of rows) {
      const bad = v && !k.startsWith("packets accepted");
      counters.append(h("dt", k), h("dd", { dataset: { counter: k }, class: bad ? "nonzero" : "" }, fmt(v)));
    }
    const nodes = ["l", "f"].filter((s) => e[`safety_${s}`]);
    nodeBox.hidden = !nodes.length;
    clear(nodeBox).append(...nodes.map((s) => h("div", `${s === "l" ? "leader" : "follower"} node: `, pill(e[`safety_${s}`]))));
  }
  renderCounters({});

  function renderSafety(state) {
    const s = state || "unknown";
    if (s === lastSafety) return;
    lastSafety = s;
    setSafetyState(s);
    clear(safetyBox).append(
      h("p", "State: ", pill(s, s.replace("_", " "))),
      s !== "normal" && s !== "unknown"
        ? h("p", h("button.btn.btn-primary#resume", { type: "button", on: { click: doResume } }, "Resume after safe hold"),
          h("br"), h("small.muted", "The arms stay in the safe state until you resume explicitly."))
        : h("p.muted", "Normal operation. The red E-STOP (top right, Ctrl+Shift+E) stops every trial."));
  }
  async function doResume() {
    try { const r = await api.resume(); renderSafety(r.safety || "normal"); toast("resumed: safety normal", "ok"); } catch (e) { toast(`resume failed: ${e.message}`, "error"); }
  }
  api.safety().then((s) => renderSafety(s.safety ?? s.state)).catch(() => renderSafety(feed.last?.safety));

  // ---- keys -----------------------------------------------------------------------
  const keyState = { leader: {}, follower: {} };
  function drawKeys() {
    const rows = ["leader", "follower"].map((n) => h("tr", { dataset: { node: n } },
      h("th", n), h("td.num", { dataset: { field: "epoch" } }, keyState[n].epoch ?? "—"),
      h("td.mono", { dataset: { field: "fingerprint" }, title: keyState[n].fingerprint || "" }, short(keyState[n].fingerprint)),
      h("td", keyState[n].group ? [keyState[n].group, isInsecure(keyState[n].group) ? h("span.badge.badge-warn", "insecure") : null] : "—")));
    clear(keysBox).append(
      h("table.compact#keys-table", h("thead", h("tr", h("th", "node"), h("th", "epoch"), h("th", "fingerprint"), h("th", "group"))), h("tbody", rows)),
      h("div.actions",
        h("button.btn#rotate-leader", { type: "button", on: { click: () => rotate("leader") } }, "Rotate leader"),
        h("button.btn#rotate-follower", { type: "button", on: { click: () => rotate("follower") } }, "Rotate follower"),
        h("button.btn#rotate-both", { type: "button", on: { click: () => rotate("both") } }, "Rotate both")));
  }
  function setKeys(list) {
    for (const k of list) {
      if (!k || !keyState[k.node]) continue;
      const cur = keyState[k.node];
      if (cur.epoch == null || Number(k.epoch) >= Number(cur.epoch)) keyState[k.node] = { ...k };
    }
    drawKeys();
  }
  function renderLiveKeys(e) {
    const ks = [];
    const g = e.group ?? runGroup;
    if (e.epoch_l != null) ks.push({ node: "leader", epoch: e.epoch_l, fingerprint: e.fingerprint_l, group: g ?? keyState.leader.group });
    if (e.epoch_f != null) ks.push({ node: "follower", epoch: e.epoch_f, fingerprint: e.fingerprint_f, group: g ?? keyState.follower.group });
    if (Array.isArray(e.keys)) ks.push(...e.keys);
    const changed = ks.some((k) => keyState[k.node] && (keyState[k.node].epoch !== k.epoch || keyState[k.node].fingerprint !== k.fingerprint));
    if (changed) setKeys(ks);
  }
  async function loadKeys() {
    try {
      const r = await api.keys();
      const list = api.listOf(r, "keys", "nodes", "current").items;
      setKeys(list.filter((k) => !k.retired));
    } catch (e) { drawKeys(); keysBox.prepend(h("p.error", e.message)); }
  }
  async function rotate(node) {
    try {
      const r = await api.rotateKeys(node);
      setKeys(api.listOf(r, "keys", "rotated").items);
      toast(`rotated ${node} key(s)`, "ok");
    } catch (e) { toast(`rotate failed: ${e.message}`, "error"); }
  }
  drawKeys();
  loadKeys();

  // ---- trial start/stop -------------------------------------------------------------
  async function startTrial() {
    const f = form.elements;
    const body = {
      scenario: f.scenario.value, kind: f.kind.value, mode: f.mode.value, group: f.group.value,
      period_s: Number(f.period_ms.value) / 1000, duration_s: Number(f.duration_s.value),
    };
    const btn = document.getElementById("start");
    btn.disabled = true;
    try {
      const r = await api.createRun(body);
      const id = r.id ?? r.run_id ?? r.run?.id;
      follow(id);
      renderRun({ run_id: id, status: r.status || "queued", progress: 0 });
      toast(`started run ${id}`, "ok");
      loadKeys();
    } catch (e) {
      toast(`could not start: ${e.message}`, "error");
    } finally { btn.disabled = false; }
  }
  async function stopTrial() {
    if (currentRun == null) return;
    try { await api.stopRun(currentRun); toast(`stopping run ${currentRun}`); } catch (e) { toast(`stop failed: ${e.message}`, "error"); }
  }

  disposers.push(feed.subscribe(onLive));
  return () => { for (const d of disposers) d(); for (const { u } of plots) u.destroy(); };
}

export function short(fp) {
  if (!fp) return "—";
  const s = String(fp);
  return s.length > 16 ? `${s.slice(0, 8)}…${s.slice(-6)}` : s;
}
