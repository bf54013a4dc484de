// uPlot helpers: theme-aware options, linked x axes (cursor sync + zoom sync), wheel zoom
// and drag pan, event markers.
import uPlot from "uplot";

export { uPlot };

const css = (name, fallback) =>
  getComputedStyle(document.documentElement).getPropertyValue(name).trim() || fallback;

export const COLORS = {
  leader: () => css("--c-leader", "#2f6fd6"),
  follower: () => css("--c-follower", "#e0781f"),
  third: () => css("--c-third", "#2a9d5b"),
  fourth: () => css("--c-fourth", "#a347c9"),
};
export const PALETTE = ["--c-leader", "--c-follower", "--c-third", "--c-fourth", "--c-fifth"];
export const paletteColor = (i) => css(PALETTE[i % PALETTE.length], "#888");

/** Tick labels that stay distinct and readable: no "0, 0, -0" for tiny values. */
export function tickValues(splits) {
  const fin = splits.filter((v) => Number.isFinite(v));
  if (!fin.length) return splits.map(() => "");
  const maxAbs = Math.max(...fin.map(Math.abs));
  let incr = Infinity;
  for (let i = 1; i < fin.length; i++) incr = Math.min(incr, Math.abs(fin[i] - fin[i - 1]));
  if (!Number.isFinite(incr) || incr === 0) incr = maxAbs || 1;
  const clean = (s) => (/^-0(\.0*)?(e[+-]?0)?$/.test(s) ? s.slice(1) : s);
  if (maxAbs !== 0 && (maxAbs < 1e-3 || maxAbs >= 1e5)) {
    const digits = Math.min(6, Math.max(1, Math.ceil(Math.log10(maxAbs / incr) + 1e-9)));
    return splits.map((v) => (Number.isFinite(v) ? (Math.abs(v) < incr * 1e-6 ? "0" : clean(v.toExponential(digits))) : ""));
  }
  const dec = Math.min(10, Math.max(0, -Math.floor(Math.log10(incr) + 1e-9)));
  return splits.map((v) => (Number.isFinite(v) ? (Math.abs(v) < incr * 1e-6 ? "0" : clean(v.toFixed(dec))) : ""));
}

/** A legend/readout value: 4 significant digits, scientific for tiny or huge numbers. */
export function readout(v) {
  if (v == null || Number.isNaN(v)) return "—";
  if (v === 0) return "0";
  const a = Math.abs(v);
  return a >= 1e5 || a < 1e-3 ? v.toExponential(3) : Number(v.toPrecision(4)).toString();
}

function axis(label, isX = false) {
  return {
    label, stroke: css("--fg-muted", "#666"), labelSize: label ? 16 : 0,
    size: isX ? (label ? 44 : 28) : 64, space: isX ? 60 : 22,
    values: (u, splits) => tickValues(splits),
    grid: { stroke: css("--grid", "#8883"), width: 1 },
    ticks: { stroke: css("--grid", "#8883"), width: 1 },
    font: "11px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif",
  };
}

/** Wheel zoom (x) and drag-with-shift/middle-button pan. */
function wheelPanPlugin() {
  return {
    hooks: {
      ready(u) {
        const over = u.over;
        over.addEventListener("wheel", (e) => {
          e.preventDefault();
          const { left } = u.cursor;
          const xv = u.posToVal(left ?? over.clientWidth / 2, "x");
          const { min, max } = u.scales.x;
          const f = e.deltaY < 0 ? 0.8 : 1.25;
          u.setScale("x", { min: xv - (xv - min) * f, max: xv + (max - xv) * f });
        }, { passive: false });
        over.addEventListener("mousedown", (e) => {
          if (!(e.shiftKey || e.button === 1)) return;
          e.preventDefault(); e.stopPropagation();
          const x0 = e.clientX, { min, max } = u.scales.x;
          const perPx = (max - min) / over.clientWidth;
          const move = (ev) => {
            const dx = (ev.clientX - x0) * perPx;
            u.setScale("x", { min: min - dx, max: max - dx });
          };
          const up = () => { removeEventListener("mousemove", move); removeEventListener("mouseup", up); };
          addEventListener("mousemove", move); addEventListener("mouseup", up);
        }, true);
      },
    },
  };
}

/** Vertical lines at event times: markers = [{t, kind}] */
function markerPlugin(getMarkers) {
  return {
    hooks: {
      draw(u) {
        const ms = getMarkers();
        if (!ms || !ms.length) return;
        const { ctx } = u, { top, height } = u.bbox;
        ctx.save();
        for (const m of ms) {
          const x = Math.round(u.valToPos(m.t, "x", true));
          if (x < u.bbox.left || x > u.bbox.left + u.bbox.width) continue;
          ctx.strokeStyle = m.kind && /fault|estop|reject/.test(m.kind) ? css("--danger", "#d33") : css("--warn", "#c90");
          ctx.setLineDash([4, 3]);
          ctx.lineWidth = 1;
          ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + height); ctx.stroke();
        }
        ctx.restore();
      },
    },
  };
}

/** Links the x scale of several plots (zoom one -> all follow). */
export class LinkedX {
  constructor() { this.plots = new Set(); this.busy = false; this.listeners = []; }
  add(u) { this.plots.add(u); }
  remove(u) { this.plots.delete(u); }
  onChange(fn) { this.listeners.push(fn); }
  apply(src, min, max) {
    // uPlot fires setScale with null bounds while a plot initializes: ignore those.
    if (this.busy || !Number.isFinite(min) || !Number.isFinite(max) || max <= min) return;
    this.busy = true;
    for (const u of this.plots) if (u !== src) u.setScale("x", { min, max });
    this.busy = false;
    for (const fn of this.listeners) fn(min, max);
  }
  range() {
    for (const u of this.plots) return { min: u.scales.x.min, max: u.scales.x.max };
    return null;
  }
}

/**
 * Create a time plot.
 * @param {HTMLElement} el  container
 * @param {object} o {title, yLabel, series: [{label, color, dash}], height, syncKey, link, live, markers}
 */
export function timePlot(el, o) {
  const width = Math.max(200, el.clientWidth || 400);
  const xLabel = o.xLabel || "time [s]";
  const series = [{ label: xLabel, value: (u, v) => (v == null ? "—" : v.toFixed(3)) }];
  for (const s of o.series) {
    series.push({
      label: s.label, stroke: s.color, width: s.pointsOnly ? 0 : 1.5, dash: s.dash, spanGaps: !!s.spanGaps,
      points: s.pointsOnly ? { show: true, size: 5, fill: s.color, stroke: s.color } : { show: false },
      paths: s.pointsOnly ? () => null : undefined,
      value: (u, v) => readout(v),
    });
  }
  const plugins = [];
  if (!o.live) plugins.push(wheelPanPlugin());
  if (o.markers) plugins.push(markerPlugin(o.markers));
  const opts = {
    title: o.title, width, height: Math.max(MIN_HEIGHT, o.height || DEFAULT_HEIGHT), series, plugins,
    // the legend is the hover readout: every series' value at the cursor
    legend: { show: true, live: true },
    scales: { x: { time: false } },
    axes: [axis(xLabel, true), axis(o.yLabel || "")],
    cursor: o.live ? { show: true, drag: { x: false, y: false }, points: { show: false } } : {
      sync: o.syncKey ? { key: o.syncKey, setSeries: true } : undefined,
      drag: { x: true, y: false, setScale: true },
    },
    hooks: {},
  };
  if (o.link) {
    opts.hooks.setScale = [(u, key) => { if (key === "x") o.link.apply(u, u.scales.x.min, u.scales.x.max); }];
  }
  const data = o.data || [[], ...o.series.map(() => [])];
  const u = new uPlot(opts, data, el);
  if (o.link) o.link.add(u);
  el.classList.add("plot");
  el.uplot = u; // for tests and the devtools console
  u.root.setAttribute("role", "img");
  u.root.setAttribute("aria-label", o.title || "plot");
  resizeHandle(el, u);
  return u;
}

export const DEFAULT_HEIGHT = 240;
export const MIN_HEIGHT = 220;

/** A drag handle under the plot: the user sets its height (kept while the page lives). */
function resizeHandle(el, u) {
  const grip = document.createElement("div");
  grip.className = "plot-resize";
  grip.title = "drag to resize the plot";
  grip.setAttribute("role", "separator");
  grip.setAttribute("aria-orientation", "horizontal");
  grip.addEventListener("pointerdown", (e) => {
    e.preventDefault();
    const y0 = e.clientY, h0 = u.height;
    grip.setPointerCapture(e.pointerId);
    const move = (ev) => u.setSize({ width: u.width, height: Math.min(900, Math.max(MIN_HEIGHT, h0 + ev.clientY - y0)) });
    const up = () => { grip.removeEventListener("pointermove", move); grip.removeEventListener("pointerup", up); };
    grip.addEventListener("pointermove", move);
    grip.addEventListener("pointerup", up);
  });
  el.append(grip);
}

/** Resize every plot in a list to its container's width (call on window resize). */
export function fitWidth(plots) {
  for (const u of plots) {
    const w = u.root.parentElement ? u.root.parentElement.clientWidth : 0;
    if (w > 100 && Math.abs(w - u.width) > 2) u.setSize({ width: w, height: u.height });
  }
}
