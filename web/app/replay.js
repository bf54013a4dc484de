// 3D replay of an archived run (run detail page): the run's own read-only Viser scene
// (/viser-replay/<id>/, see server/scene_replay.py) with a time scrubber — play, pause,
// speed, step — whose cursor is a line on every plot of the page; clicking a plot puts
// the scrubber at that time. Playback runs here: the page moves the server's cursor
// (PUT /replays/<id>/cursor), one request in flight at a time, so a slow link or a busy
// machine lowers the update rate instead of queueing requests.
import * as api from "./api.js";
import { fmt, toast } from "./util.js";

const SPEEDS = [0.25, 0.5, 1, 2, 4];

/**
 * The replay card.
 * @param {Function} h  element helper
 * @param {number} runId
 * @param {{plots: object[], link: object}} view  the page's uPlot instances and LinkedX
 */
export function replayCard(h, runId, view) {
  let state = null;          // last cursor state from the server
  let rid = null;
  let want = null, inflight = false;
  let playing = false, playT = 0, lastFrame = 0, raf = 0;
  let closed = false;

  const openBtn = h("button.btn.btn-primary#replay-open", { type: "button", on: { click: () => open() } }, "Open 3D replay");
  const playBtn = h("button.btn#replay-play", { type: "button", disabled: true, on: { click: () => (playing ? pause() : play()) } }, "▶ Play");
  const backBtn = h("button.btn#replay-back", { type: "button", disabled: true, title: "one stored sample back", on: { click: () => step(-1) } }, "◀ Step");
  const fwdBtn = h("button.btn#replay-fwd", { type: "button", disabled: true, title: "one stored sample forward", on: { click: () => step(1) } }, "Step ▶");
  const speedSel = h("select#replay-speed", { disabled: true, "aria-label": "playback speed" },
    SPEEDS.map((s) => h("option", { value: String(s), selected: s === 1 }, `${s}×`)));
  const scrub = h("input#replay-scrub", { type: "range", min: "0", max: "0", step: "1", value: "0", disabled: true, "aria-label": "replay time" });
  const timeEl = h("span.muted#replay-time", "—");
  const frame = h("div.replay-frame", { hidden: true });
  const closeBtn = h("button.btn.btn-small#replay-close", { type: "button", hidden: true, on: { click: () => close() } }, "Close replay");
  const el = h("section.card#replay-card",
    h("div.card-head", h("h2", "3D replay ", h("small.muted", "both arms, contact block and torque rings from the stored samples · click a plot to jump there")),
      h("div.actions", openBtn, closeBtn)),
    h("div.replay-controls", playBtn, backBtn, fwdBtn, speedSel, scrub, timeEl),
    frame);

  scrub.addEventListener("input", () => { pause(); seek({ index: Number(scrub.value) }); });

  // ---- the plot cursor ---------------------------------------------------------------
  const lines = new Map();
  function cursorLine(u) {
    let d = lines.get(u);
    if (!d) {
      d = document.createElement("div");
      d.className = "replay-cursor";
      d.hidden = true;
      u.over.append(d);
      lines.set(u, d);
      let down = null;
      u.over.addEventListener("mousedown", (e) => { down = [e.clientX, e.clientY]; });
      u.over.addEventListener("click", (e) => {
        // a click, not the end of a zoom drag
        if (!rid || !down || Math.abs(e.clientX - down[0]) > 3 || Math.abs(e.clientY - down[1]) > 3) return;
        const t = u.posToVal(e.offsetX, "x");
        if (Number.isFinite(t)) { pause(); seek({ t }); }
      });
    }
    return d;
  }
  function drawCursor() {
    for (const u of view.plots) {
      const d = cursorLine(u);
      if (!state) { d.hidden = true; continue; }
      const x = u.valToPos(state.t, "x");
      d.hidden = !(x >= 0 && x <= u.over.clientWidth);
      d.style.left = `${x}px`;
    }
  }
  view.link.onChange(() => requestAnimationFrame(drawCursor));

  // ---- the server's cursor -----------------------------------------------------------
  function apply(s) {
    state = s;
    scrub.value = String(s.index);
    timeEl.textContent = `t = ${fmt(s.t)} s · sample ${s.index + 1}/${s.n}`;
    el.dataset.index = String(s.index);
    el.dataset.t = String(s.t);
    drawCursor();
  }
  function seek(at) {
    want = at;
    if (!inflight) pump();
  }
  async function pump() {
    while (want && rid && !closed) {
      const at = want; want = null; inflight = true;
      try { apply(await api.seekReplay(rid, at)); } catch (ex) {
        inflight = false; pause();
        if (ex.status === 404) { toast(`3D replay closed: ${ex.message}`, "warn"); reset(); }
        else toast(`replay: ${ex.message}`, "error");
        return;
      }
      inflight = false;
      el.dataset.seeks = String(Number(el.dataset.seeks || 0) + 1);
    }
  }
  function step(d) { pause(); if (state) seek({ index: Math.max(0, Math.min(state.n - 1, state.index + d)) }); }

  function play() {
    if (!state) return;
    if (state.index >= state.n - 1) playT = state.t0; else playT = state.t;
    playing = true; playBtn.textContent = "❚❚ Pause"; el.dataset.playing = "1";
    lastFrame = performance.now();
    raf = requestAnimationFrame(tick);
  }
  function pause() {
    playing = false; cancelAnimationFrame(raf);
    playBtn.textContent = "▶ Play"; el.dataset.playing = "0";
  }
  function tick(now) {
    if (!playing || !state) return;
    // no updates while the tab is hidden (browsers also stop rAF there)
    const dt = Math.min(0.25, (now - lastFrame) / 1000);
    lastFrame = now;
    playT += dt * Number(speedSel.value);
    if (playT >= state.t1) { playT = state.t1; seek({ t: playT }); pause(); return; }
    if (!inflight) seek({ t: playT });
    raf = requestAnimationFrame(tick);
  }
  const onHidden = () => { if (document.hidden) pause(); };
  document.addEventListener("visibilitychange", onHidden);
  // the tab closes: free the server's replay scene now rather than at its idle timeout
  const onPageHide = () => { if (rid) api.closeReplay(rid, true).catch(() => {}); };
  addEventListener("pagehide", onPageHide);

  // ---- open / close ------------------------------------------------------------------
  async function open() {
    openBtn.disabled = true;
    try {
      const s = await api.openReplay(runId);
      if (closed) { api.closeReplay(s.id).catch(() => {}); return; }
      rid = s.id;
      el.dataset.replayId = rid;
      scrub.max = String(s.n - 1);
      for (const c of [playBtn, backBtn, fwdBtn, speedSel, scrub]) c.disabled = false;
      frame.replaceChildren(h("iframe#replay-scene", { src: s.url, title: `3D replay of run ${runId}`, loading: "eager" }));
      frame.hidden = false; openBtn.hidden = true; closeBtn.hidden = false;
      apply(s);
    } catch (ex) {
      toast(`could not open the 3D replay: ${ex.message}`, "error");
      openBtn.disabled = false;
    }
  }
  function reset() {
    rid = null; state = null; delete el.dataset.replayId;
    for (const c of [playBtn, backBtn, fwdBtn, speedSel, scrub]) c.disabled = true;
    frame.replaceChildren(); frame.hidden = true;
    openBtn.hidden = false; openBtn.disabled = false; closeBtn.hidden = true;
    timeEl.textContent = "—";
    drawCursor();
  }
  function close() {
    pause();
    const id = rid;
    reset();
    if (id) api.closeReplay(id).catch(() => {});
  }

  return {
    el,
    destroy() {
      closed = true;
      document.removeEventListener("visibilitychange", onHidden);
      removeEventListener("pagehide", onPageHide);
      close();
    },
  };
}
