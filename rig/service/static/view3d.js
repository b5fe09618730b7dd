// A rotatable 3D view of the tracked mesh over the decoded point cloud, rendered in software:
// a z-buffered triangle rasterizer (flat, Lambert-shaded) and z-tested point splats, into canvas ImageData.
// Coordinates are the camera's (OpenCV: x right, y down, z forward, mm); the default view is the camera's.
"use strict";

class View3D {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.W = canvas.width;
    this.H = canvas.height;
    this.image = this.ctx.createImageData(this.W, this.H);
    this.depth = new Float32Array(this.W * this.H);
    this.vertices = null; // Float32Array (3N)
    this.faces = null; // Int32Array (3F)
    this.cloud = null; // Float32Array (3M)
    this.showMesh = true;
    this.showCloud = true;
    this.reset();
    this.dirty = true;
    this.renders = 0;
    this._drag = null;
    canvas.addEventListener("mousedown", (e) => { this._drag = [e.clientX, e.clientY]; e.preventDefault(); });
    window.addEventListener("mouseup", () => { this._drag = null; });
    window.addEventListener("mousemove", (e) => {
      if (!this._drag) return;
      this.rotate((e.clientX - this._drag[0]) * 0.01, (e.clientY - this._drag[1]) * 0.01);
      this._drag = [e.clientX, e.clientY];
    });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.zoom *= Math.exp(-e.deltaY * 0.001);
      this.dirty = true;
    }, { passive: false });
    canvas.addEventListener("dblclick", () => this.reset());
  }

  reset() { this.yaw = 0; this.pitch = 0; this.zoom = 1; this.center = null; this.dirty = true; }

  rotate(dyaw, dpitch) {
    this.yaw += dyaw;
    this.pitch = Math.max(-1.5, Math.min(1.5, this.pitch + dpitch));
    this.dirty = true;
  }

  setFaces(faces) { this.faces = faces; this.dirty = true; }
  setMesh(vertices) { this.vertices = vertices; this.dirty = true; }
  setCloud(points) { this.cloud = points; this.dirty = true; }

  _frame() {
    // Centre and extent from the mesh (else the cloud), kept until reset so the view doesn't jump.
    const src = this.vertices || this.cloud;
    if (!src || src.length < 3) return false;
    if (!this.center) {
      let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
      for (let i = 0; i < src.length; i += 3) {
        for (let a = 0; a < 3; a++) {
          const v = src[i + a];
          if (v < lo[a]) lo[a] = v;
          if (v > hi[a]) hi[a] = v;
        }
      }
      this.center = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2];
      this.extent = Math.max(hi[0] - lo[0], hi[1] - lo[1], 1);
    }
    return true;
  }

  _transform(src) {
    // Rotate about the centre (yaw about y, then pitch about x) and scale to pixels: (x, y, depth) per point.
    const n = src.length / 3, out = new Float32Array(src.length);
    const cy = Math.cos(this.yaw), sy = Math.sin(this.yaw), cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    const s = this.zoom * 0.85 * Math.min(this.W, this.H) / this.extent;
    const [c0, c1, c2] = this.center, hw = this.W / 2, hh = this.H / 2;
    for (let i = 0; i < n; i++) {
      const x = src[3 * i] - c0, y = src[3 * i + 1] - c1, z = src[3 * i + 2] - c2;
      const x1 = cy * x + sy * z, z1 = -sy * x + cy * z;
      const y2 = cp * y - sp * z1, z2 = sp * y + cp * z1;
      out[3 * i] = hw + s * x1;
      out[3 * i + 1] = hh + s * y2;
      out[3 * i + 2] = z2;
    }
    return { p: out, scale: s };
  }

  render() {
    if (!this.dirty) return;
    this.dirty = false;
    const W = this.W, H = this.H, img = this.image.data, depth = this.depth;
    for (let i = 0; i < W * H; i++) {
      img[4 * i] = 11; img[4 * i + 1] = 13; img[4 * i + 2] = 16; img[4 * i + 3] = 255;
    }
    depth.fill(Infinity);
    if (!this._frame()) { this.ctx.putImageData(this.image, 0, 0); return; }
    if (this.showMesh && this.vertices && this.faces) this._mesh();
    if (this.showCloud && this.cloud) this._cloud();
    this.ctx.putImageData(this.image, 0, 0);
    this.renders += 1;
    this.canvas.dataset.renders = String(this.renders);
  }

  _mesh() {
    const { p } = this._transform(this.vertices);
    const f = this.faces, W = this.W, H = this.H, img = this.image.data, depth = this.depth;
    const nv = p.length / 3;
    for (let t = 0; t < f.length; t += 3) {
      const a = f[t], b = f[t + 1], c = f[t + 2];
      if (a >= nv || b >= nv || c >= nv) continue;
      const ax = p[3 * a], ay = p[3 * a + 1], az = p[3 * a + 2];
      const bx = p[3 * b], by = p[3 * b + 1], bz = p[3 * b + 2];
      const cx = p[3 * c], cy = p[3 * c + 1], cz = p[3 * c + 2];
      if (!(isFinite(ax) && isFinite(bx) && isFinite(cx))) continue;
      const area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax);
      if (area === 0) continue;
      // Normal in view space (pixels, pixels, mm: scale-free enough for Lambert with light from the viewer).
      const ux = bx - ax, uy = by - ay, uz = bz - az, vx = cx - ax, vy = cy - ay, vz = cz - az;
      const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      const shade = 0.25 + 0.75 * Math.abs(nz) / (Math.hypot(nx, ny, nz) || 1);
      const r = 225 * shade, g = 170 * shade, bl = 140 * shade;
      const x0 = Math.max(0, Math.floor(Math.min(ax, bx, cx))), x1 = Math.min(W - 1, Math.ceil(Math.max(ax, bx, cx)));
      const y0 = Math.max(0, Math.floor(Math.min(ay, by, cy))), y1 = Math.min(H - 1, Math.ceil(Math.max(ay, by, cy)));
      const inv = 1 / area;
      for (let y = y0; y <= y1; y++) {
        const py = y + 0.5;
        for (let x = x0; x <= x1; x++) {
          const px = x + 0.5;
          const w0 = ((bx - px) * (cy - py) - (by - py) * (cx - px)) * inv;
          const w1 = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) * inv;
          const w2 = 1 - w0 - w1;
          if (w0 < 0 || w1 < 0 || w2 < 0) continue;
          const z = w0 * az + w1 * bz + w2 * cz, k = y * W + x;
          if (z >= depth[k]) continue;
          depth[k] = z;
          img[4 * k] = r; img[4 * k + 1] = g; img[4 * k + 2] = bl;
        }
      }
    }
  }

  _cloud() {
    // 2x2 splats a little (1 mm) toward the viewer: where scan and mesh agree the dots speckle the mesh;
    // where the scan lies in front, they cover it; beyond the mesh they show the rest of the scan.
    const { p } = this._transform(this.cloud);
    const W = this.W, H = this.H, img = this.image.data, depth = this.depth, n = p.length / 3;
    let zlo = Infinity, zhi = -Infinity;
    for (let i = 0; i < n; i++) { const z = p[3 * i + 2]; if (z < zlo) zlo = z; if (z > zhi) zhi = z; }
    const span = Math.max(zhi - zlo, 1e-6);
    for (let i = 0; i < n; i++) {
      const x0 = Math.floor(p[3 * i]), y0 = Math.floor(p[3 * i + 1]), z = p[3 * i + 2] - 1.0;
      const t = (z - zlo) / span, r = 70 + 60 * (1 - t), g = 150 + 80 * (1 - t);
      for (let dy = 0; dy < 2; dy++) {
        for (let dx = 0; dx < 2; dx++) {
          const x = x0 + dx, y = y0 + dy;
          if (x < 0 || y < 0 || x >= W || y >= H) continue;
          const k = y * W + x;
          if (z >= depth[k]) continue;
          depth[k] = z;
          img[4 * k] = r; img[4 * k + 1] = g; img[4 * k + 2] = 235;
        }
      }
    }
  }
}

window.View3D = View3D;
