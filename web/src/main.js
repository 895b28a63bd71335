// ar-puppeteer headset page: connection screen, then an immersive-ar (or -vr) session that
// streams both controllers' grip poses (and target-ray orientations) and buttons every XR
// frame and draws what the leader says.
import * as THREE from 'three';
import { Link } from './net.js';
import { Panel } from './panel.js';
import { Robot, loadRobot, makeSphere, makeBaseMarker, makeController, setPalette } from './scene.js';
import { SceneObjects } from './objects.js';
import { CameraPanel } from './cameras.js';

const state = {
  connected: false, hello: null, status: null, statusCount: 0, sent: 0, mode: null,
  firstRenderMs: null, meshesLoaded: false, rttMs: null, refused: null, error: null,
  haptics: [],  // [{why, hand}] per controller pulse sent
};
window.arpState = state;  // read by the tests and the benchmark; the page itself never needs it

const $ = (id) => document.getElementById(id);
function setLine(id, text, cls) {
  const el = $(id);
  el.textContent = text;
  el.className = cls;
}

// ---------------------------------------------------------------- three.js scene
const renderer = new THREE.WebGLRenderer({ antialias: true, alpha: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
renderer.setSize(window.innerWidth, window.innerHeight);
renderer.xr.enabled = true;
renderer.xr.setReferenceSpaceType('local-floor');
$('view').appendChild(renderer.domElement);

const scene = new THREE.Scene();
const background = new THREE.Color(0x1d2127);
scene.background = background;
const camera = new THREE.PerspectiveCamera(60, window.innerWidth / window.innerHeight, 0.02, 50);
camera.position.set(1.1, 1.0, 1.2);
camera.lookAt(0, 0.4, 0);
scene.add(camera);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404850, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(1, 3, 2);
scene.add(sun);
const grid = new THREE.GridHelper(4, 20, 0x556070, 0x363c46);
scene.add(grid);

const panel = new Panel();
panel.mesh.position.set(0, -0.2, -0.6);
panel.mesh.rotation.x = -0.25;
camera.add(panel.mesh);
panel.mesh.visible = false;  // in view only inside XR; the connection screen shows it on desktop
state.panel = panel;  // tests read panel.drawn (the wrapped lines)

const objects = new SceneObjects(scene);
state.objects = objects;  // tests read objects.positions()
// One view per arm: its arm, ghost, sphere and base marker. A single-arm leader's hello has no
// `arms` (one view from its top-level fields); a pair's lists every arm, and its status carries
// each arm's poses and state in `arms`, in the same order.
const views = [];
state.views = views;  // tests read views[i].sphereColor and the arms' link poses
let arm = null;    // views[0]'s, what single-arm tests read as arpState.arm / .ghost
let ghost = null;
// Neutral controller rings: the UI's colours (sphere, ghost) each keep one meaning.
const controllers = { right: makeController(0xf2f2f2), left: makeController(0x8c96a3) };
scene.add(controllers.right, controllers.left);

window.addEventListener('resize', () => {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
});

// ---------------------------------------------------------------- link to the leader
const token = new URLSearchParams(location.search).get('token') || '';
const wsUrl = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws?token=${encodeURIComponent(token)}`;

function addView(spec, single) {
  // The elbow handle (arms whose TOML names an elbow_frame; single-arm only): a second sphere
  // with the grasp sphere's colours, at its own grasp radius, so "inside" is what is drawn.
  const elbow = single && spec.elbow_radius_m ? makeSphere(spec.elbow_radius_m) : null;
  const view = { name: spec.name || null, hand: spec.hand || null, arm: null, ghost: null,
                 sphere: makeSphere(spec.sphere_radius_m), base: makeBaseMarker(),
                 sphereColor: null, elbow, elbowColor: null };
  scene.add(view.sphere, view.base);
  if (elbow) {
    elbow.visible = false;   // until a status places it
    scene.add(elbow);
  }
  views.push(view);
  loadRobot(spec.mesh).then((gltf) => {
    view.arm = new Robot(gltf, spec.links, false);
    view.ghost = new Robot(gltf, spec.links, true);
    scene.add(view.arm.root, view.ghost.root);
    if (view === views[0]) {
      arm = view.arm;
      ghost = view.ghost;
      state.arm = arm;      // tests hide their meshes to compare pictures
      state.ghost = ghost;
    }
    state.meshesLoaded = views.every((v) => v.arm);
    if (state.status) applyStatus(state.status);
  }).catch((e) => { state.error = `meshes: ${e}`; });
}

function onHello(msg) {
  state.hello = msg;
  state.connected = true;
  setPalette(msg.palette);
  if (!views.length) for (const spec of msg.arms || [msg]) addView(spec, !msg.arms);
  updateConnectScreen();
}

function applyView(view, s) {
  if (view.arm) {
    view.arm.setPoses(s.arm);
    view.ghost.setPoses(s.ghost);
    view.ghost.setGhostOk(s.ghost_ok);
  }
  if (s.sphere_xr) {
    view.sphere.position.fromArray(s.sphere_xr.p);
    view.sphere.userData.setState(s.sphere);
    view.sphereColor = view.sphere.material.color.getHex();
  }
  if (view.elbow && s.elbow_xr) {
    view.elbow.visible = true;
    view.elbow.position.fromArray(s.elbow_xr.p);
    view.elbow.userData.setState(s.elbow_xr.state);
    view.elbowColor = view.elbow.material.color.getHex();
  }
  if (s.base_xr) {
    view.base.position.fromArray(s.base_xr.p);
    view.base.quaternion.fromArray(s.base_xr.q);
  }
}

function applyStatus(s) {
  const parts = s.arms || [s];
  parts.forEach((part, i) => { if (views[i]) applyView(views[i], part); });
  if (views[0]) {
    state.sphereColor = views[0].sphereColor;
    state.elbowColor = views[0].elbowColor;
  }
  if (ghost) state.ghostColor = ghost.material.color.getHex();
  objects.setPoses(s.objects);
}

// A short vibration when the sphere turns red (FAULT) or the ghost locks, on the controllers
// that have an actuator (WebXR gamepad.hapticActuators; nothing happens where there is none).
const lastSphere = {};
const lastLocked = {};
const lastElbow = {};
let xrSession = null;
function buzz(why, intensity, ms, hand) {
  if (!xrSession) return;
  for (const src of xrSession.inputSources) {
    if (hand && src.handedness !== hand) continue;
    const act = src.gamepad && src.gamepad.hapticActuators && src.gamepad.hapticActuators[0];
    if (!act || typeof act.pulse !== 'function') continue;
    act.pulse(intensity, ms).then(() => state.haptics.push({ why, hand: src.handedness }))
      .catch(() => {});
  }
}
function hapticCues(s) {
  // A pair buzzes only the hand of the arm that faulted or locked.
  for (const part of s.arms || [s]) {
    const key = part.name || '';
    const was = lastSphere[key];
    if (part.sphere === 'FAULT' && was !== undefined && was !== 'FAULT') buzz('fault', 0.8, 120, part.hand);
    const elbow = part.elbow_xr ? part.elbow_xr.state : null;
    if (elbow === 'FAULT' && lastElbow[key] !== undefined && lastElbow[key] !== 'FAULT') buzz('fault', 0.8, 120, part.hand);
    lastElbow[key] = elbow;
    if (part.locked && lastLocked[key] === false) buzz('lock', 1.0, 200, part.hand);
    lastSphere[key] = part.sphere;
    lastLocked[key] = part.locked;
  }
}

function onStatus(s) {
  state.status = s;
  state.statusCount += 1;
  hapticCues(s);
  if (s.echo) state.rttMs = performance.now() - s.echo.ms;
  applyStatus(s);
  updateConnectScreen();
}

function onLinkState(text, cls) {
  if (cls !== 'ok') state.connected = false;
  if (link && link.refused) state.refused = link.refused;
  setLine('st-server', text, cls);
  updateConnectScreen();
}

function updateConnectScreen() {
  const s = state.status;
  if (s) {
    setLine('st-follower', `Follower: ${s.connection_line || s.connection}`,
            s.follower_present ? 'ok' : 'wait');
    const lock = s.locked ? `Leader: locked (${(s.lock_reasons || []).join(', ') || s.message})`
                          : (s.streaming ? 'Leader: streaming' : 'Leader: ready');
    setLine('st-lock', lock, s.locked ? 'wait' : 'ok');
  }
  $('enter').disabled = !(state.connected && state.hello) || !!state.mode;
}

function panelLines() {
  const s = state.status;
  if (!state.connected) return [[state.refused ? 'REFUSED' : 'NO SERVER', '#ff6060', 34],
                                [state.refused || 'reconnecting…', '#dddddd', 28]];
  if (!s) return [['WAITING', '#e8b93c', 34], ['waiting for leader status', '#dddddd', 28]];
  if (s.arms) return pairLines(s);
  // LOCKED is violet like the locked ghost; red is kept for a FAULT.
  const elbow = s.elbow_xr;
  const head = s.locked ? ['LOCKED', '#b27bff', 40]
    : faulted(s) ? ['FAULT', '#ff5050', 40]
      : (s.streaming ? ['STREAMING', '#3ccf6e', 40] : ['READY', '#8fb8ff', 40]);
  const why = s.notice ? s.notice
    : s.locked ? (s.lock_reasons || []).join('; ') || s.message
      : elbow && elbow.state !== 'IDLE' && elbow.state !== 'HOVER'
        ? `elbow ${elbow.state}${elbow.fault_reason ? ': ' + elbow.fault_reason : ''}`
        : `sphere ${s.sphere}${s.fault_reason ? ': ' + s.fault_reason : ''}`;
  const ms = (v) => (v == null ? '–' : `${v.toFixed(0)} ms`);
  const rec = s.recording;
  const recLine = !s.recorder_present ? ['Y: no recorder (ar-puppeteer record)', '#7d8590', 22]
    : rec && rec.active ? [`REC ● ${rec.task || ''} ep ${rec.episode ?? ''}`, '#ff5050', 24]
      : ['Y: start recording', '#aab3bf', 24];
  const lines = [head, [why, '#dddddd', 24]];
  const todo = action(s);
  if (todo) lines.push([todo, '#ffd27a', 24]);
  lines.push([`input ${ms(s.input_lag_ms && s.input_lag_ms.p99)}  latency ${ms(s.latency_ms)}  lag ${ms(s.lag_ms)}`,
              '#dddddd', 22],
             [`follower ${s.connection}  page rtt ${ms(state.rttMs)}  robot rtt ${ms(s.network_rtt_ms)}`,
              '#aab3bf', 22], recLine);
  if (s.trial) lines.push(trialLine(s.trial));
  return lines;
}

function faulted(s) {
  return s.sphere === 'FAULT' || !!(s.elbow_xr && s.elbow_xr.state === 'FAULT');
}

function headOf(s) {
  return s.locked ? ['LOCKED', '#b27bff'] : s.sphere === 'FAULT' ? ['FAULT', '#ff5050']
    : (s.streaming ? ['STREAMING', '#3ccf6e'] : ['READY', '#8fb8ff']);
}

// A pair: one line per arm (its hand, its state, why), then what to do, then the numbers.
function pairLines(s) {
  const lines = [];
  for (const part of s.arms) {
    const [word, colour] = headOf(part);
    lines.push([`${part.name.toUpperCase()} (${part.hand}) ${word}`, colour, 30]);
    const why = part.locked ? (part.lock_reasons || []).join('; ') || part.message
      : `sphere ${part.sphere}${part.fault_reason ? ': ' + part.fault_reason : ''}`;
    lines.push([why, '#dddddd', 22]);
  }
  if (s.arms.some((p) => p.locked)) lines.push(['Press Y (left) to realign the locked arm', '#ffd27a', 24]);
  else if (s.arms.some((p) => p.sphere === 'FAULT')) lines.push(['Let go of A / X, then grasp again', '#ffd27a', 24]);
  const ms = (v) => (v == null ? '–' : `${v.toFixed(0)} ms`);
  lines.push([`latency ${ms(s.latency_ms)}  rtt ${ms(state.rttMs)}  B: place the pair`, '#aab3bf', 22]);
  return lines;
}

// What the operator can do about the state shown, with the headset's own buttons (the
// desktop panel says the same with its own: Realign, let go).
function action(s) {
  if (s.locked) {
    if (s.comms_lost && !s.follower_present) return 'Press X to realign once the follower is back';
    if (!s.follower_present) return 'Waiting for the follower to answer';
    return 'Press X (left) to realign: leader := follower';
  }
  if (faulted(s)) return 'Let go of A, then grasp again';
  return '';
}

function trialLine(t) {
  const secs = Math.max(0, Math.ceil(t.remaining_s));
  const clock = `${Math.floor(secs / 60)}:${String(secs % 60).padStart(2, '0')}`;
  const unit = t.unit || '';
  const score = t.score == null ? '' : ` · score ${t.score}${unit}/${t.max_score}${unit}`;
  if (t.state === 'success') return [`SUCCESS ${t.elapsed_s.toFixed(1)} s${score || ' · L-trig: new'}`, '#3ccf6e', 26];
  if (t.state === 'timeout') return [`TIME UP${score} · L-trig: new`, '#ff6060', 26];
  if (t.started === false) return [`task ${clock} · starts at grasp`, '#e8b93c', 26];
  return [`task ${clock} left${score}`, '#e8b93c', 26];
}

function onScene(msg) {
  state.sceneMsg = msg;
  objects.setBodies(msg);
  if (state.status) objects.setPoses(state.status.objects);
}

let cameraPanel = null;
const link = new Link(wsUrl, { onHello, onStatus, onScene, onState: onLinkState,
                               onBinary: (buf) => cameraPanel.onBinary(buf) });
state.link = link;
cameraPanel = new CameraPanel(scene, link);
state.cameras = cameraPanel;  // tests read cameras.stats

// ---------------------------------------------------------------- XR session
async function chooseMode() {
  if (!navigator.xr) return null;
  if (await navigator.xr.isSessionSupported('immersive-ar').catch(() => false)) return 'immersive-ar';
  if (await navigator.xr.isSessionSupported('immersive-vr').catch(() => false)) return 'immersive-vr';
  return null;
}

async function enterXr() {
  const mode = await chooseMode();
  if (!mode) {
    setLine('st-lock', 'This browser has no WebXR (open the page in the Quest browser over https)', 'bad');
    return;
  }
  const session = await navigator.xr.requestSession(mode, { requiredFeatures: ['local-floor'] });
  state.mode = mode;
  scene.background = mode === 'immersive-ar' ? null : background;  // passthrough shows through
  grid.visible = mode !== 'immersive-ar';
  session.addEventListener('end', () => {
    state.mode = null;
    scene.background = background;
    grid.visible = true;
    controllers.right.visible = controllers.left.visible = false;
    panel.mesh.visible = false;
    $('connect').style.display = '';
    updateConnectScreen();
  });
  xrSession = session;
  session.addEventListener('end', () => { xrSession = null; });
  await renderer.xr.setSession(session);
  panel.mesh.visible = true;
  $('connect').style.display = 'none';
  updateConnectScreen();
}
$('enter').addEventListener('click', () => { enterXr().catch((e) => { state.error = String(e); setLine('st-lock', `XR failed: ${e}`, 'bad'); }); });

function pressed(gp, i) { return !!(gp && gp.buttons[i] && gp.buttons[i].pressed); }
function value(gp, i) {
  const v = gp && gp.buttons[i] ? gp.buttons[i].value : 0;
  return Number.isFinite(v) ? Math.min(1, Math.max(0, v)) : 0;
}

function readHands(frame) {
  // Controllers by handedness, never by index (arrival order varies); grip pose in local-floor.
  const ref = renderer.xr.getReferenceSpace();
  const out = { right: null, left: null };
  for (const src of frame.session.inputSources) {
    if (src.handedness !== 'right' && src.handedness !== 'left') continue;
    const space = src.gripSpace || src.targetRaySpace;
    const pose = space && frame.getPose(space, ref);
    const shape = controllers[src.handedness];
    if (!pose) { shape.visible = false; continue; }
    const p = pose.transform.position;
    const q = pose.transform.orientation;
    shape.visible = true;
    shape.position.set(p.x, p.y, p.z);
    shape.quaternion.set(q.x, q.y, q.z, q.w);
    const gp = src.gamepad;
    const hand = { p: [p.x, p.y, p.z], q: [q.x, q.y, q.z, q.w], trigger: value(gp, 0) };
    // Where the controller points (its target ray: ~45 deg off the grip's -Z on a Quest):
    // B aims the robot along it.
    const ray = src.gripSpace && src.targetRaySpace && frame.getPose(src.targetRaySpace, ref);
    if (ray) {
      const r = ray.transform.orientation;
      hand.r = [r.x, r.y, r.z, r.w];
    }
    if (src.handedness === 'right') { hand.a = pressed(gp, 4); hand.b = pressed(gp, 5); }
    else { hand.x = pressed(gp, 4); hand.y = pressed(gp, 5); }
    out[src.handedness] = hand;
  }
  return out;
}

let lastPanel = 0;
state.frameWorkMs = [];  // the loop's own work per frame, newest 600 (bench/xr.py reads it)
renderer.setAnimationLoop((time, frame) => {
  const workStart = performance.now();
  if (frame) {
    const hands = readHands(frame);
    if (link.send({ t: 'input', right: hands.right, left: hands.left })) state.sent += 1;
  }
  if (time - lastPanel > 100) {
    panel.update(panelLines());
    lastPanel = time;
  }
  cameraPanel.update(frame, frame ? renderer.xr.getReferenceSpace() : null, camera, state.status);
  renderer.render(scene, camera);
  if (state.firstRenderMs === null && state.meshesLoaded && views.every((v) => v.arm && v.arm.root.visible)) {
    state.firstRenderMs = performance.now();
  }
  state.frameWorkMs.push(performance.now() - workStart);
  if (state.frameWorkMs.length > 600) state.frameWorkMs.shift();
});
