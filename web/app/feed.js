// The live WebSocket feed (GET /api/v1/live): one connection, many subscribers,
// reconnect with backoff. Each message is the server's live snapshot (JSON).
import { liveUrl } from "./api.js";

const subs = new Set();
let ws = null, wanted = false, retry = 500, timer = null;
export let last = null;
export const stats = { messages: 0, connected: false };

export function subscribe(fn) {
  subs.add(fn);
  if (last) fn(last);
  return () => subs.delete(fn);
}

function setConn(on, text) {
  stats.connected = on;
  const p = document.getElementById("conn-pill");
  if (p) { p.textContent = text; p.dataset.state = on ? "normal" : "unknown"; }
}

/** Hand one live message to every subscriber (what each WebSocket message does).
 * Subscribers must stay cheap: they store state and mark the view dirty; drawing
 * happens in the next animation frame, once for any number of messages. */
export function dispatch(msg) {
  last = msg;
  stats.messages++;
  for (const fn of subs) {
    try { fn(msg); } catch (e) { console.error("live subscriber failed", e); }
  }
}

export function start() {
  wanted = true;
  if (ws) return;
  let sock;
  try { sock = new WebSocket(liveUrl()); } catch { schedule(); return; }
  ws = sock;
  sock.onopen = () => { retry = 500; setConn(true, "feed: live"); };
  sock.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch { return; }
    dispatch(msg);
  };
  sock.onclose = () => { ws = null; setConn(false, "feed: off"); if (wanted) schedule(); };
  sock.onerror = () => {};
}

function schedule() {
  clearTimeout(timer);
  timer = setTimeout(start, retry);
  retry = Math.min(retry * 2, 8000);
}

export function stop() {
  wanted = false;
  clearTimeout(timer);
  if (ws) { ws.onclose = null; ws.close(); ws = null; }
  setConn(false, "feed: off");
}
