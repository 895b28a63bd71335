// Camera panel in the headset: the image of one robot camera on a plane the operator can place.
// Frames arrive on the page's WebSocket as binary messages (uint32 LE header length, JSON header,
// JPEG; inputs/xr/cameras.py). Decoding is createImageBitmap's, off the render loop; while one
// decode runs only the newest frame waits (older ones are dropped). The canvas texture is
// redrawn only when an image arrives or the caption changes (at most 4 times a second otherwise).
// Right thumbstick press: next camera. Left grip held: the panel follows the left controller.
// A frame older than STALE_MS is dimmed and says STALE with its age: never shown as live.
import * as THREE from 'three';

export const STALE_MS = 500;
const W = 512;
const H = 424;          // 384 image + 40 caption
const IMG_H = 384;

export class CameraPanel {
  constructor(scene, link) {
    this.link = link;
    this.canvas = document.createElement('canvas');
    this.canvas.width = W;
    this.canvas.height = H;
    this.ctx = this.canvas.getContext('2d');
    this.texture = new THREE.CanvasTexture(this.canvas);
    this.texture.colorSpace = THREE.SRGBColorSpace;
    const mat = new THREE.MeshBasicMaterial({ map: this.texture, transparent: true, side: THREE.DoubleSide });
    this.mesh = new THREE.Mesh(new THREE.PlaneGeometry(0.36, 0.36 * H / W), mat);
    this.mesh.visible = false;              // until the first image
    scene.add(this.mesh);
    this.bitmap = null;                     // the image shown
    this.header = null;                     // its header
    this.receivedMs = 0;                    // performance.now() when it arrived
    this.pending = null;                    // newest frame waiting for the decoder
    this.decoding = false;
    this.placed = false;                    // default place taken, or the operator moved it
    this.carrying = false;
    this.lastStick = false;
    this.lastCaption = '';
    this.lastDraw = 0;
    this.stats = { received: 0, decoded: 0, drawn: 0, dropped: 0, seq: -1, name: null, stale: false };
  }

  onBinary(buf) {
    if (!(buf instanceof ArrayBuffer) || buf.byteLength < 4) return;
    const n = new DataView(buf).getUint32(0, true);
    if (n > 4096 || 4 + n > buf.byteLength) return;
    let header;
    try { header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n))); } catch { return; }
    if (!header || header.t !== 'camera') return;
    this.stats.received += 1;
    if (this.pending) this.stats.dropped += 1;
    this.pending = { header, blob: new Blob([new Uint8Array(buf, 4 + n)], { type: 'image/jpeg' }), at: performance.now() };
    this.decodeNext();
  }

  decodeNext() {
    if (this.decoding || !this.pending) return;
    const { header, blob, at } = this.pending;
    this.pending = null;
    this.decoding = true;
    createImageBitmap(blob).then((bmp) => {
      if (this.bitmap) this.bitmap.close();
      this.bitmap = bmp;
      this.header = header;
      this.receivedMs = at;
      this.stats.decoded += 1;
      this.stats.seq = header.seq;
      this.stats.name = header.name;
      this.dirty = true;
    }).catch(() => {}).finally(() => { this.decoding = false; this.decodeNext(); });
  }

  ageMs(now) { return this.header ? this.header.age_ms + (now - this.receivedMs) : Infinity; }

  nextCamera() {
    const names = (this.header && this.header.names) || [];
    if (names.length < 2) return;
    const at = names.indexOf(this.header.name);
    this.link.send({ t: 'camera', name: names[(at + 1) % names.length] });
  }

  // Beside the robot as the operator sees it: 0.6 m to the right of the base, 0.45 m up,
  // facing the viewer.
  placeDefault(baseXr, camera) {
    const base = new THREE.Vector3().fromArray(baseXr.p);
    const eye = new THREE.Vector3();
    camera.getWorldPosition(eye);
    const toBase = base.clone().sub(eye).setY(0);
    if (toBase.lengthSq() < 1e-6) toBase.set(0, 0, -1);
    toBase.normalize();
    const right = new THREE.Vector3().crossVectors(toBase, new THREE.Vector3(0, 1, 0)).normalize();
    this.mesh.position.copy(base).addScaledVector(right, 0.6).add(new THREE.Vector3(0, 0.45, 0));
    this.mesh.lookAt(eye.x, this.mesh.position.y, eye.z);
    this.placed = true;
  }

  // Once per rendered frame: buttons, placement, redraw when something changed. Ages are on
  // performance.now()'s clock (an XR frame's own time may be on another).
  update(frame, refSpace, camera, status) {
    const now = performance.now();
    if (frame && refSpace) this.readButtons(frame, refSpace);
    if (!this.placed && status && status.base_xr) this.placeDefault(status.base_xr, camera);
    if (!this.bitmap) return;
    this.mesh.visible = true;
    const age = this.ageMs(now);
    const stale = age > STALE_MS;
    const caption = stale ? `${this.header.name} · STALE ${(age / 1000).toFixed(1)} s`
      : `${this.header.name} · ${this.header.rate_hz.toFixed(0)} Hz · ${age.toFixed(0)} ms`;
    if (!this.dirty && (caption === this.lastCaption || now - this.lastDraw < 250)) return;
    this.draw(caption, stale);
    this.lastCaption = caption;
    this.lastDraw = now;
    this.dirty = false;
  }

  draw(caption, stale) {
    const c = this.ctx;
    c.clearRect(0, 0, W, H);
    c.fillStyle = 'rgba(15, 18, 22, 0.85)';
    c.fillRect(0, 0, W, H);
    c.globalAlpha = stale ? 0.3 : 1.0;
    const bmp = this.bitmap;
    const s = Math.min(W / bmp.width, IMG_H / bmp.height);
    c.drawImage(bmp, (W - bmp.width * s) / 2, (IMG_H - bmp.height * s) / 2, bmp.width * s, bmp.height * s);
    c.globalAlpha = 1.0;
    c.fillStyle = stale ? '#e8b93c' : '#dddddd';
    c.font = '26px sans-serif';
    const more = ((this.header.names || []).length > 1) ? '  (R-stick: next)' : '';
    c.fillText(caption + more, 14, IMG_H + 30);
    this.texture.needsUpdate = true;
    this.stats.drawn += 1;
    this.stats.stale = stale;
  }

  readButtons(frame, refSpace) {
    for (const src of frame.session.inputSources) {
      const gp = src.gamepad;
      if (!gp) continue;
      if (src.handedness === 'right') {
        const stick = !!(gp.buttons[3] && gp.buttons[3].pressed);
        if (stick && !this.lastStick) this.nextCamera();
        this.lastStick = stick;
      } else if (src.handedness === 'left') {
        const grip = !!(gp.buttons[1] && gp.buttons[1].pressed);
        const space = src.gripSpace || src.targetRaySpace;
        const pose = grip && space && frame.getPose(space, refSpace);
        if (pose) {   // carried 15 cm above the hand, facing the same way as the hand
          const p = pose.transform.position;
          const q = pose.transform.orientation;
          this.mesh.quaternion.set(q.x, q.y, q.z, q.w);
          this.mesh.position.set(p.x, p.y, p.z).add(new THREE.Vector3(0, 0.15, 0));
          this.placed = true;
        }
        this.carrying = !!pose;
      }
    }
  }
}
