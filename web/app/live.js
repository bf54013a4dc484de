// Live page: 3D scene (iframe of /viser/), trial form, start/stop, safety + resume,
// key rotation, live plots fed by the WebSocket (ring buffers, rAF redraw <= 30 Hz),
// counters.
import * as api from "./api.js";
import * as feed from "./feed.js";
import { setSafetyState } from "./safety.js";
import { loadArms, loadMeta, plotGroups, signalChooser } from "./columns.js";
import { capFrames } from "./frames.js";
import { fitWidth, timePlot } from "./plots.js";
import { Ring } from "./ring.js";
import { sideColor } from "./sides.js";
import { clear, clock, field, fmt, h, outcomeOf, pending, pill, requireRole, select, toast } from "./util.js";

const FALLBACK_SCENARIOS = ["free-motion", "hard-block", "soft-block"];
export const GROUPS = [
  { value: "ffdhe2048", label: "ffdhe2048 (RFC 7919, ≈112-bit)" },
  { value: "ffdhe3072", label: "ffdhe3072 (RFC 7919, ≈128-bit)" },
  { value: "ffdhe4096", label: "ffdhe4096 (RFC 7919, ≈150-bit)" },
  { value: "safe-128", label: "safe-128 ⚠ INSECURE (seed demo)" },
  { value: "safe-64", label: "safe-64 ⚠ INSECURE (tests only)" },
];
export const isInsecure = (g) => /^safe-/.test(String(g || ""));

/** The most the follower moves while it re-synchronizes to the leader after a resume
 * (encbilat.node.resync.RESYNC_MAX_SPEED_DEG_S; shown in the resume hint). */
export const RESYNC_MAX_SPEED_DEG_S = 45;
const RING = 900; // samples kept per channel (~30 s at 30 Hz)
const FRAME_MS = 33; // redraw at most ~30 Hz
const MAX_FRAME_MS = 500; // ... and at least 2 Hz, however slow the machine
const DRAW_BUDGET_MS = 8; // plot drawing per frame before the rest waits for the next
const PLOT_DUTY = 0.25; // the live plots' most share of the main thread
const INPUT_HOLD_MS = 150; // no plot drawing this long after a click or key press
const UI_MS = 100; // run box and counters: at most 10 updates per second
const OFFSCREEN_MS = 1000; // plots out of view: redrawn once a second
const SOFTWARE_SCENE_FPS = 15; // the 3D scene's frame cap where WebGL runs on the CPU

/** The samples of a live entry (server/live.py LiveMessage, docs/server.md "Live feed"):
 * an active real-time run is one sample (its `t` and the per-joint channels such as
 * `theta_l_yaw`); a batch entry (status, progress) has none. */
export function extractSamples(entry) {
  return entry && typeof entry === "object" && typeof entry.t === "number" ? [entry] : [];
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

/** What a 409 on start means, in console terms (the server's text names the API). */
export function explainBlockedStart(err, safety, active) {
  const msg = String((err && err.message) || err || "");
  if (/safety|e-stop|estop|safe hold|resume/i.test(msg) || safety === "estop" || safety === "safe_hold") {
    const from = safety === "safe_hold" ? "safe hold" : "e-stop";
    return `Cannot start: the lab is in ${from}. Press “Resume from ${from}” in the Safety panel first (operators only).`;
  }
  if (/real-time run (\d+)/.test(msg)) {
    const id = /real-time run (\d+)/.exec(msg)[1];
    return `Cannot start: real-time run ${id} is using the arms. Stop it first, or choose kind “batch”.`;
  }
  if (/disabled/.test(msg)) return "Cannot start: real-time trials are disabled on this server; choose kind “batch”.";
  return `Could not start: ${msg}${active ? "" : ""}`;
}

/** Elapsed and remaining time of a run: realtime from the sample time, batch from progress. */
export function runTimes(e, run, nowMs = Date.now()) {
  const dur = run && typeof run.duration_s === "number" ? run.duration_s : null;
  if (e.kind === "realtime" || (run && run.kind === "realtime")) {
    const t = typeof e.t === "number" ? Math.max(0, e.t) : null;
    if (t == null || !dur) return { progress: null, elapsed: t, remaining: null };
    return { progress: Math.min(1, t / dur), elapsed: t, remaining: Math.max(0, dur - t) };
  }
  const p = typeof e.progress === "number" ? e.progress : null;
  const started = run && run.started ? Date.parse(run.started.endsWith("Z") || /[+-]\d\d:?\d\d$/.test(run.started) ? run.started : `${run.started}Z`) : NaN;
  const elapsed = Number.isFinite(started) ? Math.max(0, (nowMs - started) / 1000) : null;
  const remaining = p && p > 0.01 && elapsed != null ? (elapsed * (1 - p)) / p : null;
  return { progress: p, elapsed, remaining };
}

/** "elapsed 0:12 of 0:40 · remaining 0:28" (real time) or, for a batch trial whose
 * wall time differs from its trial time, "elapsed 0:07 · remaining 0:03 · 6 s trial". */
export function progressText(tm, total, realtime) {
  const rem = tm.remaining == null ? "estimating…" : clock(tm.remaining);
  if (realtime) return `elapsed ${clock(tm.elapsed)}${total ? ` of ${clock(total)}` : ""} · remaining ${rem}`;
  return `elapsed ${clock(tm.elapsed)} · remaining ${rem}${total ? ` · ${fmt(total)} s trial` : ""}`;
}

/** True when WebGL is rendered on the CPU (SwiftShader, llvmpipe...): no GPU. */
export function softwareWebGL() {
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    if (!gl) return true;
    const ext = gl.getExtension("WEBGL_debug_renderer_info");
    const r = String(ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER));
    gl.getExtension("WEBGL_lose_context")?.loseContext();
    return /swiftshader|llvmpipe|softpipe|software|basic render/i.test(r);
  } catch { return false; }
}

export async function render(main, ctx = {}) {
  const user = ctx.session && ctx.session.user;
  const disposers = [];
  let currentRun = null; // id of the run this page follows
  let lastSafety = null;
  let runGroup = null; // key group of the followed run
  let seenActive = false; // the followed run was in the live state
  let lastSampleT = -Infinity;
  let runInfo = null; // the followed run's stored record (duration, kind, started)
  const meta = await loadMeta().catch(() => new Map());
  const liveCols = [...meta.values()].filter((m) => m.kind !== "flag" && m.kind !== "counter").map((m) => m.name);
  if (!liveCols.includes("t")) liveCols.unshift("t");
  const ring = new Ring(RING, liveCols);

  // ---- layout --------------------------------------------------------------------
  // The 3D scene renders continuously (WebGL); on a machine without a GPU it competes
  // with the console for the page's main thread, so it can be switched off (per user).
  const sceneKey = `encbilat.scene.${user ? user.name : "anonymous"}`;
  const stored = localStorage.getItem(sceneKey);
  const software = softwareWebGL();
  // no stored choice: start paused where WebGL runs in software (no GPU)
  let sceneOn = stored ? stored !== "off" : !software;
  const scene = h("iframe#scene", { src: sceneOn ? "/viser/" : "about:blank", title: "3D scene of the leader and follower arms", loading: "eager" });
  const sceneToggle = h("button.btn.btn-small#scene-toggle", { type: "button", on: { click: () => {
    sceneOn = !sceneOn;
    try { localStorage.setItem(sceneKey, sceneOn ? "on" : "off"); } catch { /* private mode */ }
    scene.src = sceneOn ? "/viser/" : "about:blank";
    scene.hidden = !sceneOn;
    sceneToggle.textContent = sceneOn ? "Hide 3D" : "Show 3D";
  } } }, sceneOn ? "Hide 3D" : "Show 3D");
  scene.hidden = !sceneOn;
  const sceneNote = h("p.muted.small#scene-note", { hidden: sceneOn || !software || !!stored },
    "3D scene paused: this browser draws WebGL in software (no GPU), which would slow the console. “Show 3D” turns it on.");
  sceneToggle.addEventListener("click", () => { sceneNote.hidden = true; });
  // A hidden tab gets no scene updates at all: the scene disconnects (its WebSocket
  // and WebGL stop; the server then sends one viewer less) and reconnects when shown.
  const onSceneVisibility = () => {
    if (!sceneOn) return;
    const want = document.hidden ? "about:blank" : "/viser/";
    if (!scene.src.endsWith(want)) scene.src = want;
    scene.dataset.paused = document.hidden ? "hidden-tab" : "";
  };
  document.addEventListener("visibilitychange", onSceneVisibility);
  const plotsEl = h("div.plots#live-plots", { dataset: { samples: "0" } });
  const counters = h("dl.counters#counters");
  const runBox = h("div#active-run", h("p.muted", "No trial running."));
  const safetyBox = h("div#safety-box");
  const nodeBox = h("div.node-states#node-states", { hidden: true });
  const keysBox = h("div#keys-box", h("p.muted", "Loading keys…"));

  const scenarioSel = select("scenario", FALLBACK_SCENARIOS, "free-motion");
  const armSel = select("arm", ["seed"], "seed");
  loadArms().then((arms) => {
    clear(armSel).append(...arms.map((a) => h("option", { value: a.name, selected: a.name === "seed" },
      `${a.name} (${a.joints.map((j) => j.name).join(", ")})`)));
  }).catch(() => {});
  const form = h("form.trial-form#trial-form", { on: { submit: (e) => { e.preventDefault(); startTrial(); } } },
    field("Scenario", scenarioSel), h("p.muted.small#scenario-info"),
    field("Arm", armSel, "the arm preset: its joints are plotted and drawn in the 3D scene"),
    h("div.row2",
      field("Kind", select("kind", [{ value: "batch", label: "batch (lock-step)" }, { value: "realtime", label: "real-time (nodes)" }], "batch")),
      field("Mode", select("mode", ["encrypted", "plain"], "encrypted"))),
    field("Key group", select("group", GROUPS, "ffdhe2048"), "⚠ marks groups that are not secure"),
    h("div.row2",
      field("Period T (ms)", h("input", { name: "period_ms", type: "number", min: "0.5", max: "500", step: "any", value: "10" })),
      field("Duration (s)", h("input", { name: "duration_s", type: "number", min: "0.1", step: "any", placeholder: "scenario default" }), "empty: the scenario's own duration")),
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

  const chooserSlot = h("div#live-chooser");
  main.append(h("div.live-grid",
    h("section.card.scene-card", h("div.card-head", h("h2", "3D scene"), sceneToggle), sceneNote, scene),
    h("aside.side",
      h("section.card", h("h2", "Trial"), form, runBox),
      h("section.card", h("h2", "Safety"), safetyBox, nodeBox),
      h("section.card", h("h2", "Keys"), keysBox),
      h("section.card", h("h2", "Counters"), counters)),
    h("section.card.plots-card", h("h2", "Live signals ", h("small.muted#live-info", "waiting for data")), chooserSlot, plotsEl)));

  // scenarios from the server (keep the fallback on error)
  const scenarioInfo = new Map();
  const showScenario = () => {
    const sc = scenarioInfo.get(scenarioSel.value);
    const el = document.getElementById("scenario-info");
    if (el) el.textContent = sc ? `${sc.description || ""}${sc.duration_s ? ` · default duration ${fmt(sc.duration_s)} s` : ""}` : "";
    form.elements.duration_s.placeholder = sc && sc.duration_s ? `scenario default: ${fmt(sc.duration_s)}` : "scenario default";
  };
  scenarioSel.addEventListener("change", showScenario);
  api.scenarios().then((r) => {
    const items = api.listOf(r, "scenarios").items.map((s) => (typeof s === "string" ? { name: s } : s)).filter((s) => s && s.name);
    if (items.length) {
      const cur = scenarioSel.value;
      clear(scenarioSel);
      for (const sc of items) {
        scenarioInfo.set(sc.name, sc);
        scenarioSel.append(h("option", { value: sc.name, selected: sc.name === cur, title: sc.description || "" }, sc.name));
      }
      showScenario();
    }
  }).catch(() => {});

  // ---- plots (groups and labels from the column metadata) -----------------------------
  const groups = plotGroups(liveCols, meta);
  const plots = []; // created when their first sample arrives
  const made = new Set();
  const chooser = signalChooser(h, groups, user, "live", (gid, on) => {
    const box = plotsEl.querySelector(`[data-plot="${gid}"]`);
    if (box) { box.hidden = !on; if (on) requestAnimationFrame(onResize); }
    dirty = true;
  });
  chooserSlot.append(chooser.el);
  const colsOf = (g) => g.series.flatMap((x) => (x.col ? [x.col] : x.needs));
  function ensurePlots() {
    for (const g of groups) {
      // only shown groups get a plot (a hidden one is made when the chooser turns it on)
      if (made.has(g.id) || !chooser.shown(g) || !colsOf(g).some((c) => ring.has(c))) continue;
      made.add(g.id);
      const series = g.series.filter((x) => (x.col ? ring.has(x.col) : x.needs.every((c) => ring.has(c))));
      const box = h("div.plot-box", { dataset: { plot: g.id } });
      box.hidden = !chooser.shown(g);
      // keep the metadata order whatever arrives first
      const after = [...plotsEl.children].find((el) => groups.findIndex((x) => x.id === el.dataset.plot) > groups.indexOf(g));
      plotsEl.insertBefore(box, after || null);
      if (io) io.observe(box);
      const u = timePlot(box, {
        title: g.title, yLabel: g.yLabel, live: true,
        series: series.map((x) => ({ label: x.label, color: sideColor(x.side), dash: x.dash })),
      });
      plots.push({ u, g, series });
    }
  }
  function onResize() { fitWidth(plots.map((p) => p.u)); }
  addEventListener("resize", onResize);
  disposers.push(() => removeEventListener("resize", onResize));

  // The plots are redrawn from the rings, never per WebSocket message: messages only
  // mark them dirty, and one pass redraws each plot once. A pass draws plots until
  // DRAW_BUDGET_MS is spent in a frame and goes on in the next one, so a click waits
  // for one plot at most, not all of them; plots scrolled out of view are redrawn once
  // a second only; the next pass starts no sooner than its cost / PLOT_DUTY later (the
  // plots take at most that share of the main thread), and not within INPUT_HOLD_MS of
  // an input event, so the frame that answers a click carries no plot work.
  let dirty = false, lastDraw = -Infinity, raf = 0, interval = FRAME_MS;
  let queue = [], passCost = 0, redraws = 0, holdUntil = 0, lastUi = -Infinity;
  let latestEntry = null; // the newest live entry not yet shown (run box, counters)
  const visible = new Set(); // plot boxes on screen
  const io = typeof IntersectionObserver === "function" ? new IntersectionObserver((items) => {
    for (const it of items) {
      if (it.isIntersecting) { visible.add(it.target); dirty = true; } else visible.delete(it.target);
    }
  }) : null;
  disposers.push(() => io && io.disconnect());
  const onScreen = (u) => !io || visible.has(u.root.parentElement);
  const onInput = () => {
    holdUntil = performance.now() + INPUT_HOLD_MS;
    if (scene.frameStats) scene.frameStats.hold();
  };
  for (const ev of ["pointerdown", "keydown"]) addEventListener(ev, onInput, true);
  disposers.push(() => { for (const ev of ["pointerdown", "keydown"]) removeEventListener(ev, onInput, true); });
  // The scene draws on this page's main thread: where WebGL runs in software its frames
  // are capped (SOFTWARE_SCENE_FPS), and on any machine it draws none while the user
  // clicks or types in the console (the same INPUT_HOLD_MS as the plots).
  const sceneFps = software ? SOFTWARE_SCENE_FPS : 0;
  const paceScene = () => {
    try {
      const w = scene.contentWindow;
      if (!w || !/\/viser\//.test(String(w.location.href))) return;
      scene.frameStats = capFrames(w, { minIntervalMs: () => (sceneFps ? 1000 / sceneFps : 0), holdUntil: () => holdUntil });
      scene.dataset.maxFps = sceneFps ? String(sceneFps) : "";
    } catch { /* another origin: nothing to pace */ }
  };
  scene.addEventListener("load", paceScene);

  let lastFull = -Infinity;
  function startPass(now) {
    ensurePlots();
    // plots scrolled out of view are brought up to date once a second only
    const all = now - lastFull >= OFFSCREEN_MS;
    if (all) lastFull = now;
    const shown = plots.filter(({ u }) => !(u.root.parentElement && u.root.parentElement.hidden) && (all || onScreen(u)));
    const need = [...new Set(["t", ...shown.flatMap(({ series }) => series.flatMap((x) => (x.col ? [x.col] : x.needs)))])];
    const cols = ring.view(need);
    const byName = Object.fromEntries(need.map((n, i) => [n, cols[i]]));
    const t = byName.t.slice();
    queue = shown.map((p) => ({ ...p, t, byName }));
    passCost = 0;
  }
  function drawOne({ u, g, series, t, byName }) {
    const ys = series.map((x) => {
      const arr = x.col ? byName[x.col].slice() : x.derive(byName).map((v) => (Number.isFinite(v) ? v : null));
      return g.scale ? arr.map((v) => (v == null ? null : g.scale(v))) : arr;
    });
    u.setData([t, ...ys]);
  }
  function frame(now) {
    raf = requestAnimationFrame(frame);
    if (latestEntry && now - lastUi >= UI_MS) {
      const e = latestEntry; latestEntry = null; lastUi = now;
      renderRun(e); renderCounters(e);
    }
    if (now < holdUntil) return;
    if (!queue.length) {
      if (!dirty || now - lastDraw < interval) return;
      dirty = false; lastDraw = now;
      startPass(now);
    }
    const t0 = performance.now();
    // the first plot of a frame is always drawn: a pass always ends
    while (queue.length) {
      drawOne(queue.shift());
      if (performance.now() - t0 >= DRAW_BUDGET_MS) break;
    }
    passCost += performance.now() - t0;
    if (queue.length) return;
    redraws++;
    interval = Math.min(MAX_FRAME_MS, Math.max(FRAME_MS, passCost / PLOT_DUTY));
    Object.assign(plotsEl.dataset, { samples: String(ring.total), redraws: String(redraws), intervalMs: interval.toFixed(0) });
    document.getElementById("live-info").textContent = `${ring.count} samples shown · ${ring.total} received · run ${currentRun ?? "—"}`;
  }
  raf = requestAnimationFrame(frame);
  disposers.push(() => cancelAnimationFrame(raf));

  function ingest(s, serverTime) {
    const t = typeof s.t === "number" ? s.t : serverTime;
    if (typeof t !== "number" || t <= lastSampleT) return;
    lastSampleT = t;
    ring.push({ ...s, t });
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
      latestEntry = entry; // shown by the next frame: several messages, one update
      if (entry.epoch_l != null || entry.epoch_f != null) renderLiveKeys(entry);
    } else if (currentRun != null && seenActive) {
      // the followed run left the live state: show its stored final status
      seenActive = false;
      latestEntry = null; // the stored final status replaces it
      const id = currentRun;
      clearNodes();
      const show = () => api.getRun(id).then((r) => {
        if (currentRun !== id) return;
        runInfo = r;
        renderRun({ run_id: id, status: r.status, outcome: r.outcome, progress: r.progress, ended: true });
        // the stored status lands a moment after the live entry goes: look again
        if (r.status === "running" || r.status === "queued") setTimeout(show, 500);
      }).catch(() => {});
      show();
    }
  }

  function follow(id) {
    if (currentRun === id) return;
    currentRun = id;
    latestEntry = null; // an entry of the run followed before is not shown any more
    runGroup = null; runInfo = null;
    ring.clear(); lastSampleT = -Infinity; dirty = true;
    if (id != null) api.getRun(id).then((r) => { if (currentRun === id) { runGroup = r.group; runInfo = r; } }).catch(() => {});
  }

  function renderRun(e) {
    // real-time nodes report their safety inside the active state (estop / safe_hold)
    const nodeSafety = e.safety && e.safety !== "running" && e.safety !== "normal" ? e.safety : null;
    const st = e.ended ? outcomeOf(e) : nodeSafety || e.status || (e.kind === "realtime" ? "running" : "");
    const running = !e.ended && (["running", "queued", "hold", "safe_hold", "estop"].includes(st) || (e.kind === "realtime" && !st));
    const tm = e.ended ? { progress: 1, elapsed: null, remaining: 0 } : runTimes(e, runInfo);
    const total = runInfo && runInfo.duration_s;
    const p = tm.progress;
    clear(runBox).append(
      h("div.run-line", h("a", { href: `#/runs/${e.run_id}` }, `run ${e.run_id}`), " ",
        pill(st || "unknown", (st || "—").replace(/_/g, " ")), runInfo ? h("span.muted", ` ${runInfo.kind} · ${runInfo.scenario}`) : null),
      h("div.run-progress#run-progress", { dataset: { progress: p == null ? "" : p.toFixed(4) } },
        h("progress", { max: 1, value: p ?? 0, "aria-label": "trial progress" }),
        h("span.num#progress-pct", p == null ? "—" : `${(p * 100).toFixed(0)} %`),
        h("span.times.muted#progress-times", e.ended ? `ended · ${outcomeOf(e).replace(/_/g, " ")}`
          : progressText(tm, total, runInfo && runInfo.kind === "realtime"))));
    const stop = document.getElementById("stop");
    stop.disabled = !running;
    requireRole(stop, user, "operator", "Stopping a trial");
  }

  function clearNodes() {
    clear(nodeBox);
    nodeBox.hidden = true;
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
    // zero counters say nothing: one "rejected packets" line unless some reason counted
    const nonzero = Object.entries(rejected).filter(([, n]) => n);
    rows.push(...accepted, ...(nonzero.length ? nonzero : [["rejected packets", 0]]));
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
    const from = s === "safe_hold" ? "safe hold" : "e-stop";
    let resumeBtn = null;
    if (s !== "normal" && s !== "unknown") {
      resumeBtn = h("button.btn.btn-primary#resume", { type: "button", dataset: { from: s }, on: { click: doResume } }, `Resume from ${from}`);
      requireRole(resumeBtn, user, "operator", "Resuming");
    }
    clear(safetyBox).append(
      h("p", "State: ", pill(s, s.replace("_", " "))),
      resumeBtn
        ? h("p", resumeBtn, h("br"), h("small.muted#resume-hint",
          s === "estop"
            ? "Currents are zero until you resume. On resume the follower moves back to the leader at most "
            : "The follower holds its angle until you resume. On resume it moves back to the leader at most ",
          `${RESYNC_MAX_SPEED_DEG_S} °/s, then bilateral control restarts.`))
        : h("p.muted", "Normal operation. The red E-STOP (top right, Ctrl+Shift+E) zeroes the arms' currents and holds every trial."));
  }
  async function doResume() {
    const from = lastSafety === "safe_hold" ? "safe hold" : "e-stop";
    try {
      const r = await pending(document.getElementById("resume"), "Resuming…", () => api.resume());
      renderSafety(r.safety || "normal");
      toast(currentRun != null && seenActive ? `resumed from ${from}: trial ${currentRun} re-synchronizes the follower to the leader, then continues`
        : `resumed from ${from}: new trials may start`, "ok");
    } catch (e) { toast(`resume failed: ${e.message}`, "error"); }
  }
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
    for (const b of keysBox.querySelectorAll("button")) requireRole(b, user, "operator", "Key rotation");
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
      const r = await pending(document.getElementById(`rotate-${node}`), "Rotating…", () => api.rotateKeys(node));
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
      period_s: Number(f.period_ms.value) / 1000,
    };
    // empty duration: the scenario's own (the server fills it in)
    if (f.duration_s.value !== "") body.duration_s = Number(f.duration_s.value);
    if (f.arm.value && f.arm.value !== "seed") body.arm = f.arm.value; // the seed's is the default
    const btn = document.getElementById("start");
    try {
      const r = await pending(btn, "Starting…", () => api.createRun(body));
      const id = r.id ?? r.run_id ?? r.run?.id;
      follow(id);
      runInfo = r;
      renderRun({ run_id: id, status: r.status || "queued", kind: r.kind, progress: 0 });
      toast(`started run ${id}`, "ok");
      loadKeys();
    } catch (e) {
      toast(e.status === 409 ? explainBlockedStart(e, lastSafety) : `could not start: ${e.message}`, "error");
    } finally { btn.disabled = false; requireRole(btn, user, "operator", "Starting a trial"); }
  }
  async function stopTrial() {
    if (currentRun == null) return;
    try { await pending(document.getElementById("stop"), "Stopping…", () => api.stopRun(currentRun)); toast(`stopping run ${currentRun}`); } catch (e) { toast(`stop failed: ${e.message}`, "error"); }
  }

  // viewers see the controls they cannot use disabled, with the reason as a tooltip
  requireRole(document.getElementById("start"), user, "operator", "Starting a trial");
  requireRole(document.getElementById("stop"), user, "operator", "Stopping a trial");
  if (!requireRole(null, user, "operator")) for (const el of form.elements) if (el.tagName !== "BUTTON") el.disabled = true;
  disposers.push(feed.subscribe(onLive));
  return () => {
    document.removeEventListener("visibilitychange", onSceneVisibility);
    for (const d of disposers) d();
    for (const { u } of plots) u.destroy();
  };
}

export function short(fp) {
  if (!fp) return "—";
  const s = String(fp);
  return s.length > 16 ? `${s.slice(0, 8)}…${s.slice(-6)}` : s;
}
