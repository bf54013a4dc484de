// Frame pacing of a same-origin iframe (the /viser/ 3D scene): its animation loop runs
// on the console's main thread, so every frame it draws (WebGL, in software where there
// is no GPU) is time a click waits for. capFrames() wraps the iframe's
// requestAnimationFrame: at most one frame per `minIntervalMs()`, and none until
// `holdUntil()` (set while the user clicks or types in the console). Nothing is
// dropped: a deferred callback runs at the next allowed frame.

/**
 * Pace `win`'s requestAnimationFrame (and make its cancelAnimationFrame match).
 * @param {Window} win  the iframe's window (same origin)
 * @param {{minIntervalMs: () => number, holdUntil: () => number}} o  on this
 *   document's performance.now() clock
 * @returns {{frames: number, deferred: number, held: number, hold: () => void}} live
 *   counters (frames run, deferred, deferred by the input hold; for tests and the
 *   devtools) and hold(): call it on input to take back frames already requested
 */
export function capFrames(win, o) {
  const raf = win.requestAnimationFrame.bind(win), caf = win.cancelAnimationFrame.bind(win);
  const pendingIds = new Map();
  const stats = { frames: 0, deferred: 0, held: 0 };
  let last = -Infinity, nextId = 1;
  win.requestAnimationFrame = (cb) => {
    const id = nextId++;
    const entry = { timer: 0, raf: 0, go: null };
    pendingIds.set(id, entry);
    const go = entry.go = () => {
      entry.raf = raf((t) => {
        pendingIds.delete(id);
        last = performance.now();
        stats.frames++;
        cb(t);
      });
    };
    const now = performance.now();
    const paced = last + o.minIntervalMs() - now, held = o.holdUntil() - now;
    const wait = Math.max(paced, held);
    if (wait > 1) {
      stats.deferred++;
      if (held > paced) stats.held++;
      entry.timer = setTimeout(go, wait);
    } else go();
    return id;
  };
  // A frame already requested from the browser would still be drawn with the frame
  // that answers a click: hold() takes such frames back until holdUntil().
  stats.hold = () => {
    const wait = o.holdUntil() - performance.now();
    if (wait <= 1) return;
    for (const e of pendingIds.values()) {
      if (!e.raf) continue;
      caf(e.raf); e.raf = 0;
      clearTimeout(e.timer);
      e.timer = setTimeout(e.go, wait);
      stats.held++;
    }
  };
  win.cancelAnimationFrame = (id) => {
    const e = pendingIds.get(id);
    if (!e) { caf(id); return; }
    clearTimeout(e.timer);
    if (e.raf) caf(e.raf);
    pendingIds.delete(id);
  };
  return stats;
}
