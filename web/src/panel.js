// A small status panel drawn on a canvas texture: streaming / locked + reason, latency and lag.
import * as THREE from 'three';

export class Panel {
  constructor() {
    this.canvas = document.createElement('canvas');
    this.canvas.width = 512;
    this.canvas.height = 280;
    this.ctx = this.canvas.getContext('2d');
    this.texture = new THREE.CanvasTexture(this.canvas);
    this.texture.colorSpace = THREE.SRGBColorSpace;
    const mat = new THREE.MeshBasicMaterial({ map: this.texture, transparent: true, depthTest: false });
    this.mesh = new THREE.Mesh(new THREE.PlaneGeometry(0.32, 0.175), mat);
    this.mesh.renderOrder = 10;
    this.last = '';
  }

  update(lines) {
    const key = JSON.stringify(lines);
    if (key === this.last) return;
    this.last = key;
    const c = this.ctx;
    c.clearRect(0, 0, 512, 280);
    c.fillStyle = 'rgba(15, 18, 22, 0.82)';
    c.beginPath();
    c.roundRect(0, 0, 512, 280, 22);
    c.fill();
    let y = 46;
    for (const [text, color, size] of lines) {
      c.fillStyle = color;
      c.font = `${size || 30}px sans-serif`;
      c.fillText(text.slice(0, 38), 22, y);
      y += (size || 30) + 12;
    }
    this.texture.needsUpdate = true;
  }
}
