// Scene pieces: the virtual arm, its ghost, the grasp sphere, the base marker, the controllers.
// Link poses arrive in XR coordinates from the server, so nothing here does kinematics.
import * as THREE from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';

// One colour, one meaning (the desktop UI uses the same): the sphere is amber idle, blue with
// the controller inside, green grasped (lime when an arm with fewer than 6 joints follows the
// position but not the orientation), red on a FAULT only; the leader arm keeps the robot's own
// materials, solid. The ghost (the real arm) is a shell a few mm outside the arm: while aligned
// only its back faces are drawn, which the arm hides except at its silhouette (or where the real
// arm is elsewhere), a teal outline that lets the arm's own materials read through; while
// LOCKED its front faces cover the arm in translucent violet.
// `--palette paper` (the hello's `palette`) swaps in the paper's colours before anything is made.
export const SPHERE_COLORS = { IDLE: 0xff9600, HOVER: 0x2f6fff, GRASPED: 0x22cc55, FAULT: 0xff2020,
                               PARTIAL: 0xaad200 };
const SPHERE_OPACITY = { IDLE: 0.6, HOVER: 0.65, GRASPED: 0.65, FAULT: 0.8, PARTIAL: 0.65 };
export const GHOST_COLORS = { aligned: 0x00afbe, locked: 0x9632e6 };
const GHOST_SHELL_M = 0.005;
const GHOST_LOOK = {
  aligned: { opacity: 0.85, side: THREE.BackSide },
  locked: { opacity: 0.5, side: THREE.FrontSide },
};

export function setPalette(palette) {
  if (palette?.sphere) Object.assign(SPHERE_COLORS, palette.sphere);
  if (palette?.ghost) Object.assign(GHOST_COLORS, palette.ghost);
}

function inflated(geometry, d) {
  // The same surface pushed `d` metres out along its vertex normals (the ghost's shell).
  const g = geometry.clone();
  if (!g.attributes.normal) g.computeVertexNormals();
  const p = g.attributes.position;
  const n = g.attributes.normal;
  for (let i = 0; i < p.count; i++) {
    p.setXYZ(i, p.getX(i) + d * n.getX(i), p.getY(i) + d * n.getY(i), p.getZ(i) + d * n.getZ(i));
  }
  p.needsUpdate = true;
  g.computeBoundingSphere();
  return g;
}

export class Robot {
  // Link groups for one arm; `ghost` draws every mesh with one shared transparent material.
  constructor(gltfScene, links, ghost) {
    this.root = new THREE.Group();
    this.links = links.map((name) => {
      const g = new THREE.Group();
      g.name = name;
      g.visible = false;
      this.root.add(g);
      return g;
    });
    this.material = ghost
      ? new THREE.MeshStandardMaterial({ color: GHOST_COLORS.locked, transparent: true, opacity: 0.5,
                                        depthWrite: false, roughness: 0.7, side: THREE.FrontSide,
                                        emissive: GHOST_COLORS.locked, emissiveIntensity: 0.25 })
      : null;
    const index = new Map(links.map((n, i) => [n, i]));
    const meshes = [];
    gltfScene.traverse((o) => { if (o.isMesh) meshes.push(o); });
    for (const m of meshes) {
      const link = (m.name || m.parent?.name || '').split('__')[0];
      const i = index.get(link);
      if (i === undefined) continue;
      const copy = ghost ? new THREE.Mesh(inflated(m.geometry, GHOST_SHELL_M), this.material)
        : m.clone();
      copy.position.set(0, 0, 0);
      copy.quaternion.identity();
      if (ghost) copy.renderOrder = 2;
      this.links[i].add(copy);
    }
  }

  setPoses(flat) {
    if (!flat) {
      this.root.visible = false;
      return;
    }
    this.root.visible = true;
    for (let i = 0; i < this.links.length; i++) {
      const o = i * 7;
      const g = this.links[i];
      g.position.set(flat[o], flat[o + 1], flat[o + 2]);
      g.quaternion.set(flat[o + 3], flat[o + 4], flat[o + 5], flat[o + 6]);
      g.visible = true;
    }
  }

  setGhostOk(ok) {
    if (!this.material) return;
    const look = ok ? GHOST_LOOK.aligned : GHOST_LOOK.locked;
    const c = ok ? GHOST_COLORS.aligned : GHOST_COLORS.locked;
    this.material.color.setHex(c);
    this.material.emissive.setHex(c);
    this.material.opacity = look.opacity;
    if (this.material.side !== look.side) {
      this.material.side = look.side;
      this.material.needsUpdate = true;
    }
  }
}

export function loadRobot(url) {
  return new Promise((resolve, reject) => new GLTFLoader().load(url, (g) => resolve(g.scene), undefined, reject));
}

export function makeSphere(radius) {
  // Half-opaque and self-lit, so it reads against a white floor, a dark room and passthrough.
  const mat = new THREE.MeshStandardMaterial({ color: SPHERE_COLORS.IDLE, transparent: true,
                                              opacity: SPHERE_OPACITY.IDLE, depthWrite: false,
                                              emissive: SPHERE_COLORS.IDLE, emissiveIntensity: 0.35 });
  const mesh = new THREE.Mesh(new THREE.SphereGeometry(radius, 32, 16), mat);
  mesh.renderOrder = 3;
  // A dark equator ring outlines the sphere on light backgrounds.
  const ring = new THREE.Mesh(new THREE.TorusGeometry(radius, radius * 0.05, 8, 48),
                              new THREE.MeshBasicMaterial({ color: 0x202020 }));
  mesh.add(ring);
  mesh.userData.setState = (state) => {
    const c = SPHERE_COLORS[state] ?? SPHERE_COLORS.IDLE;
    mat.color.setHex(c);
    mat.emissive.setHex(c);
    mat.opacity = SPHERE_OPACITY[state] ?? SPHERE_OPACITY.IDLE;
  };
  return mesh;
}

export function makeBaseMarker() {
  const ring = new THREE.Mesh(new THREE.RingGeometry(0.1, 0.12, 48),
                              new THREE.MeshBasicMaterial({ color: 0x2f7de1, side: THREE.DoubleSide }));
  // The marker lies in the base's XY plane (world floor); its local Z is the base's up axis.
  return ring;
}

export function makeController(color) {
  // A Touch-controller-sized stand-in drawn from primitives (no CDN models on an offline LAN).
  const g = new THREE.Group();
  const bodyMat = new THREE.MeshStandardMaterial({ color: 0x2b2f36, roughness: 0.6 });
  const body = new THREE.Mesh(new THREE.CylinderGeometry(0.017, 0.021, 0.11, 16), bodyMat);
  body.rotation.x = Math.PI / 2 - 0.35;
  body.position.set(0, -0.01, 0.03);
  g.add(body);
  const ring = new THREE.Mesh(new THREE.TorusGeometry(0.04, 0.006, 8, 32),
                              new THREE.MeshStandardMaterial({ color, roughness: 0.4 }));
  ring.position.set(0, 0.02, -0.03);
  ring.rotation.x = 0.5;
  g.add(ring);
  const tip = new THREE.Mesh(new THREE.SphereGeometry(0.008, 12, 8),
                             new THREE.MeshBasicMaterial({ color: 0xffffff }));
  g.add(tip);  // the grip point the server uses
  g.visible = false;
  return g;
}
