// A live chart of the last `windowS` seconds of some channels (uPlot), redrawn at most once a
// display frame: `push(t, values)` only stores; `draw()` (from requestAnimationFrame) renders.
// x is seconds from the stream's start as this chart saw it (the first `t` pushed, or `origin`),
// axis "time (s)"; y degrees. Colour means side (right orange, solid; left blue, dashed; the
// skeleton's colours). Target bands are drawn as translucent horizontal stripes behind the lines.

import uPlot from "/vendor/uplot/uPlot.esm.js";

const COLOURS = { right: "#ff9f43", left: "#54a0ff", null: "#e0e0e0" };

/** The plot area's height: the element's, less the legend under it (one row, or more when narrow). */
function plotHeight(el) {
  const legend = el.querySelector(".u-legend");
  return Math.max(100, (el.clientHeight || 260) - (legend ? legend.offsetHeight + 6 : 44));
}

/** A y range of at least 30 degrees that holds the data and the target bands (uPlot loops
 * forever on a zero-height range, e.g. a perfectly still joint). */
function yRange(min, max, bands) {
  let lo = Number.isFinite(min) ? min : 0;
  let hi = Number.isFinite(max) ? max : 90;
  for (const b of bands) { lo = Math.min(lo, b.lo); hi = Math.max(hi, b.hi); }
  const mid = (lo + hi) / 2;
  const half = Math.max(15, (hi - lo) / 2 + 5);
  return [Math.floor((mid - half) / 10) * 10, Math.ceil((mid + half) / 10) * 10];
}

export class LiveChart {
  /** @param {HTMLElement} el @param {{label: string, side: string|null}[]} series */
  constructor(el, series, { windowS = 10, bands = [], origin = null } = {}) {
    this.el = el;
    this.windowS = windowS;
    this.origin = origin; // the stream's t at x = 0
    this.bands = bands; // [{lo, hi}]
    this.t = [];
    this.y = series.map(() => []);
    this.dirty = false;
    this.points = 0;
    const opts = {
      width: el.clientWidth || 800,
      height: plotHeight(el),
      scales: { x: { time: false, range: () => this._xRange() }, y: { range: (u, min, max) => yRange(min, max, this.bands) } },
      axes: [
        { stroke: "#f4f6f8", grid: { stroke: "#2a3038" }, font: "15px system-ui", size: 32,
          values: (u, ticks) => ticks.map((v) => `${+v.toFixed(1)} s`) }, // seconds from the start
        { stroke: "#f4f6f8", grid: { stroke: "#2a3038" }, label: "degrees", font: "15px system-ui", labelFont: "15px system-ui", labelSize: 22, size: 44 },
      ],
      legend: { show: true, live: false },
      cursor: { show: false },
      series: [{ label: "time (s)", value: (u, v) => (v === null ? "" : v.toFixed(1)) }, ...series.map((s) => ({
        label: s.label, stroke: COLOURS[s.side], width: 3, dash: s.side === "left" ? [10, 6] : undefined,
        points: { show: false },
      }))],
      hooks: { drawClear: [(u) => this._drawBands(u)] },
    };
    this.plot = new uPlot(opts, [[], ...series.map(() => [])], el);
    this.plot.setSize({ width: el.clientWidth || 800, height: plotHeight(el) }); // the legend's real height
    this._observer = new ResizeObserver(() => this.plot.setSize({ width: el.clientWidth, height: plotHeight(el) }));
    this._observer.observe(el);
  }

  push(t, values) {
    if (this.origin === null) this.origin = t;
    this.t.push(t);
    values.forEach((v, i) => this.y[i].push(Number.isFinite(v) ? v : null));
    const cut = this.t.findIndex((x) => x >= t - this.windowS - 0.5);
    if (cut > 0) {
      this.t.splice(0, cut);
      this.y.forEach((a) => a.splice(0, cut));
    }
    this.dirty = true;
  }

  /** A gap in the data (no person, stalled): lines break here instead of joining across it. */
  gap(t) { this.push(t, this.y.map(() => NaN)); }

  draw() {
    if (!this.dirty || !this.t.length) return false;
    this.plot.setData([this.t.map((x) => x - this.origin), ...this.y], true);
    this.points = this.t.length;
    this.dirty = false;
    return true;
  }

  /** The last `windowS` seconds, from 0 until the window is full. */
  _xRange() {
    const last = this.t.length ? this.t[this.t.length - 1] - this.origin : 0;
    const hi = Math.max(this.windowS, last);
    return [hi - this.windowS, hi];
  }

  _drawBands(u) {
    const ctx = u.ctx;
    for (const b of this.bands) {
      const y0 = u.valToPos(b.hi, "y", true);
      const y1 = u.valToPos(b.lo, "y", true);
      ctx.fillStyle = "rgba(91, 227, 125, 0.15)";
      ctx.fillRect(u.bbox.left, y0, u.bbox.width, y1 - y0);
    }
  }

  destroy() {
    this._observer.disconnect();
    this.plot.destroy();
  }
}
