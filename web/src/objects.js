// The follower's world (a simulated table and cubes) in the headset scene. The server sends the
// bodies once per placement ({t: "scene"}) and their poses with every status ("objects":
// [name, px, py, pz, qx, qy, qz, qw] in XR coordinates, already composed with the robot base),
// so the page only builds geometry in each body's Z-up frame and sets transforms.
import * as THREE from 'three';

function geometry(body) {
  const s = body.size_m || [];
  if (body.shape === 'box') return new THREE.BoxGeometry(s[0], s[1], s[2]);
  if (body.shape === 'sphere') return new THREE.SphereGeometry(s[0] / 2, 20, 14);
  if (body.shape === 'cylinder') {
    // three.js cylinders run along +Y; the body's axis is its local +Z
    return new THREE.CylinderGeometry(s[0] / 2, s[0] / 2, s[1], 24).rotateX(Math.PI / 2);
  }
  if (body.shape === 'plane' && s[0] > 0 && s[1] > 0) return new THREE.PlaneGeometry(s[0], s[1]);
  return null;  // an infinite plane (the floor): real in AR, the grid in VR
}

export class SceneObjects {
  constructor(parent) {
    this.root = new THREE.Group();
    this.root.name = 'scene-objects';
    parent.add(this.root);
    this.meshes = new Map();
    this.key = null;
    this.updates = 0;
  }

  setBodies(msg) {
    for (const m of this.meshes.values()) {
      m.geometry.dispose();
      m.material.dispose();
      this.root.remove(m);
    }
    this.meshes.clear();
    this.key = msg.key;
    for (const body of msg.bodies || []) {
      const geo = geometry(body);
      if (!geo) continue;
      const [r, g, b, a] = body.rgba || [0.7, 0.7, 0.7, 1];
      const mat = new THREE.MeshStandardMaterial({
        color: new THREE.Color(r, g, b), transparent: a < 1, opacity: a, roughness: 0.8,
      });
      const mesh = new THREE.Mesh(geo, mat);
      mesh.name = body.name;
      mesh.visible = false;  // until its first pose
      this.root.add(mesh);
      this.meshes.set(body.name, mesh);
    }
  }

  setPoses(objects) {
    if (!objects) return;
    for (const row of objects) {
      const mesh = this.meshes.get(row[0]);
      if (!mesh) continue;
      mesh.position.set(row[1], row[2], row[3]);
      mesh.quaternion.set(row[4], row[5], row[6], row[7]);
      mesh.visible = true;
      this.updates += 1;
    }
  }

  // For tests: name -> [x, y, z] (XR coordinates) of every drawn body.
  positions() {
    const out = {};
    for (const [name, m] of this.meshes) out[name] = m.position.toArray();
    return out;
  }
}
