// Time-series plots on a 2D canvas: frame rate, latency and tracker residual, stacked.
// Hand-written (no library): each panel has its own y axis (0 .. a rounded maximum) and shares the time axis.
"use strict";

class TimePlots {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {Array<{title: string, unit: string, series: Array<{key: string, label: string, color: string}>}>} panels
   * @param {number} capacity  samples kept (oldest dropped)
   */
  constructor(canvas, panels, capacity = 600) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.panels = panels;
    this.capacity = capacity;
    this.t = [];
    this.values = {};
    for (const p of panels) for (const s of p.series) this.values[s.key] = [];
    this.samples = 0;
    this.dirty = true;
  }

  clear() {
    this.t = [];
    for (const k in this.values) this.values[k] = [];
    this.dirty = true;
  }

  /** Add one sample: t in seconds, values by key (null or missing: a gap). */
  push(t, values) {
    this.t.push(t);
    for (const k in this.values) {
      const v = values[k];
      this.values[k].push(typeof v === "number" && isFinite(v) ? v : null);
    }
    if (this.t.length > this.capacity) {
      this.t.shift();
      for (const k in this.values) this.values[k].shift();
    }
    this.samples += 1;
    this.canvas.dataset.samples = String(this.samples);
    this.dirty = true;
  }

  static niceMax(v) {
    if (!(v > 0)) return 1;
    const e = Math.pow(10, Math.floor(Math.log10(v)));
    for (const m of [1, 2, 2.5, 5, 10]) if (v <= m * e) return m * e;
    return 10 * e;
  }

  draw() {
    if (!this.dirty) return;
    this.dirty = false;
    const ctx = this.ctx, W = this.canvas.width, H = this.canvas.height;
    ctx.clearRect(0, 0, W, H);
    const left = 58, right = 130, top = 6, gap = 22, n = this.panels.length;
    const ph = (H - top - gap * n) / n;
    const t0 = this.t.length ? this.t[0] : 0, t1 = this.t.length ? Math.max(this.t[this.t.length - 1], t0 + 1) : 1;
    const x = (t) => left + (W - left - right) * (t - t0) / (t1 - t0);
    ctx.font = "11px system-ui, sans-serif";
    this.panels.forEach((panel, i) => {
      const y0 = top + i * (ph + gap);
      let vmax = 0;
      for (const s of panel.series) for (const v of this.values[s.key]) if (v !== null && v > vmax) vmax = v;
      vmax = TimePlots.niceMax(vmax * 1.05);
      const y = (v) => y0 + ph - ph * Math.min(v, vmax) / vmax;
      ctx.strokeStyle = "#2c323b";
      ctx.fillStyle = "#8a93a0";
      ctx.lineWidth = 1;
      for (let g = 0; g <= 2; g++) {
        const v = vmax * g / 2, yy = Math.round(y(v)) + 0.5;
        ctx.beginPath(); ctx.moveTo(left, yy); ctx.lineTo(W - right, yy); ctx.stroke();
        ctx.textAlign = "right"; ctx.textBaseline = "middle";
        ctx.fillText(String(+v.toPrecision(3)), left - 4, yy);
      }
      ctx.save();
      ctx.translate(12, y0 + ph / 2); ctx.rotate(-Math.PI / 2);
      ctx.textAlign = "center"; ctx.textBaseline = "middle";
      ctx.fillText(panel.unit, 0, 0);
      ctx.restore();
      panel.series.forEach((s, j) => {
        const vals = this.values[s.key];
        ctx.strokeStyle = s.color; ctx.lineWidth = 1.5;
        ctx.beginPath();
        let pen = false;
        for (let k = 0; k < vals.length; k++) {
          if (vals[k] === null) { pen = false; continue; }
          const px = x(this.t[k]), py = y(vals[k]);
          if (pen) ctx.lineTo(px, py); else ctx.moveTo(px, py);
          pen = true;
        }
        ctx.stroke();
        const last = [...vals].reverse().find((v) => v !== null);
        ctx.fillStyle = s.color; ctx.textAlign = "left"; ctx.textBaseline = "top";
        ctx.fillText(`${s.label} ${last === undefined ? "-" : last.toFixed(panel.digits ?? 1)}`, W - right + 8, y0 + 14 * j);
      });
      ctx.fillStyle = "#e4e7eb"; ctx.textAlign = "left"; ctx.textBaseline = "top";
      ctx.fillText(panel.title, left + 4, y0 + 2);
    });
    ctx.fillStyle = "#8a93a0"; ctx.textAlign = "center"; ctx.textBaseline = "bottom";
    ctx.fillText(this.t.length ? `last ${(t1 - t0).toFixed(0)} s` : "no data yet", left + (W - left - right) / 2, H - 1);
  }
}

window.TimePlots = TimePlots;
