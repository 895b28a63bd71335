// A small status panel drawn on a canvas texture: streaming / locked, the whole reason
// (wrapped, never cut), what to do about it, latency and lag.
import * as THREE from 'three';

const W = 512;
const H = 448;
const MARGIN = 22;
const GAP = 8;

export class Panel {
  constructor() {
    this.canvas = document.createElement('canvas');
    this.canvas.width = W;
    this.canvas.height = H;
    this.ctx = this.canvas.getContext('2d');
    this.texture = new THREE.CanvasTexture(this.canvas);
    this.texture.colorSpace = THREE.SRGBColorSpace;
    const mat = new THREE.MeshBasicMaterial({ map: this.texture, transparent: true, depthTest: false });
    this.mesh = new THREE.Mesh(new THREE.PlaneGeometry(0.32, 0.32 * H / W), mat);
    this.mesh.renderOrder = 10;
    this.last = '';
    this.drawn = [];   // [{text, width, size}] of every line drawn (tests read it)
  }

  // Words of `text` in lines no wider than the panel at font size `size` (a word longer than
  // a line is broken by characters).
  wrap(text, size) {
    const c = this.ctx;
    c.font = `${size}px sans-serif`;
    const max = W - 2 * MARGIN;
    const out = [];
    let line = '';
    for (const word of String(text).split(/\s+/).filter(Boolean)) {
      const next = line ? `${line} ${word}` : word;
      if (c.measureText(next).width <= max) { line = next; continue; }
      if (line) out.push(line);
      line = word;
      while (c.measureText(line).width > max) {
        let k = line.length - 1;
        while (k > 1 && c.measureText(line.slice(0, k)).width > max) k -= 1;
        out.push(line.slice(0, k));
        line = line.slice(k);
      }
    }
    if (line) out.push(line);
    return out;
  }

  update(lines) {
    const key = JSON.stringify(lines);
    if (key === this.last) return;
    this.last = key;
    const c = this.ctx;
    c.clearRect(0, 0, W, H);
    c.fillStyle = 'rgba(15, 18, 22, 0.82)';
    c.beginPath();
    c.roundRect(0, 0, W, H, 22);
    c.fill();
    this.drawn = [];
    let y = MARGIN;
    for (const [text, color, size = 30] of lines) {
      c.fillStyle = color;
      for (const row of this.wrap(text, size)) {
        if (y + size > H - MARGIN / 2) break;   // out of room: the lines that matter come first
        y += size;
        c.font = `${size}px sans-serif`;
        c.fillText(row, MARGIN, y);
        this.drawn.push({ text: row, width: c.measureText(row).width, size });
        y += GAP;
      }
    }
    this.texture.needsUpdate = true;
  }
}

export const PANEL_TEXT_WIDTH = W - 2 * MARGIN;
