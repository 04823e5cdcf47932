// Browser AR view: organs, template, needle paths and targets in the plan frame (mm),
// the selected path and target, the needle/TCP moving live and the safety state.
// Data come from the bridge's WebSocket (/ws); see perception/ar/bridge.py.
import * as THREE from 'three';
import { OrbitControls } from './three/OrbitControls.js';

// what the page shows, readable by tests through the DevTools protocol
const state = window.arState = {
  connected: false, sceneLoaded: false, meshNames: [], holes: 0, paths: 0,
  selection: null, safety: null, tcpPlanMm: null, registration: null, frames: 0, errors: [],
};
const $ = (id) => document.getElementById(id);
const lastTime = {};  // topic -> bridge_time_s of the envelope shown
let xrActive = false;  // an immersive session draws the scene (xr.js)

// Two canvases, one over the other.  The static layer (organs, plate, paths) changes only with the
// scene or the camera; the live layer (selection, needle) is a transparent canvas on top.  A live
// update then redraws a few small meshes on a cleared canvas instead of every organ (with software
// WebGL: ~50 ms against a few ms), and the browser's compositor stacks the two.  Live objects lie
// over the organs, as an AR overlay should: the selected target stays visible inside the gland.
// No MSAA: with software WebGL (headless, or a PC without a GPU) fill rate is the frame time.
const renderer = new THREE.WebGLRenderer({ antialias: false });  // static layer
const liveRenderer = new THREE.WebGLRenderer({ antialias: false, alpha: true });
liveRenderer.setClearColor(0x000000, 0);
// software WebGL (SwiftShader: headless, or no GPU) pays per pixel in drawing and compositing:
// draw at half resolution there and let the browser scale the canvases up
const glInfo = renderer.getContext().getExtension('WEBGL_debug_renderer_info');
const glRenderer = glInfo ? String(renderer.getContext().getParameter(glInfo.UNMASKED_RENDERER_WEBGL)) : '';
state.software = /SwiftShader|llvmpipe|Software/i.test(glRenderer);
for (const r of [renderer, liveRenderer]) {
  r.setPixelRatio(state.software ? 0.5 : (window.devicePixelRatio || 1));
  r.setSize(window.innerWidth, window.innerHeight);
  r.domElement.style.position = 'absolute';
  r.domElement.style.inset = '0';
  $('view').appendChild(r.domElement);
}
liveRenderer.domElement.style.pointerEvents = 'none';  // mouse goes to the orbit controls below
const scene = new THREE.Scene();  // static layer
scene.background = new THREE.Color(0x10141a);
const live = new THREE.Scene();  // live layer
let staticDirty = true;
const camera = new THREE.PerspectiveCamera(40, window.innerWidth / window.innerHeight, 1, 5000);
camera.up.set(0, -1, 0);  // plan y (template rows, posterior in the MRI) points down the screen
const controls = new OrbitControls(camera, renderer.domElement);
for (const layer of [scene, live]) {
  layer.add(new THREE.HemisphereLight(0xffffff, 0x303040, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 1.4);
  sun.position.set(-200, -300, -400);
  layer.add(sun);
}

const organs = new THREE.Group(); scene.add(organs);
const plate = new THREE.Group(); scene.add(plate);
const pathsGroup = new THREE.Group(); scene.add(pathsGroup);
const selectedGroup = new THREE.Group(); live.add(selectedGroup);

// needle / TCP: a thin cylinder along the tool z axis, tip at the TCP
const needle = new THREE.Group();
const shaft = new THREE.Mesh(new THREE.CylinderGeometry(0.6, 0.6, 120, 12),
                             new THREE.MeshLambertMaterial({ color: 0x9fd8ff }));
shaft.rotation.x = Math.PI / 2; shaft.position.z = -60;  // tool z forward: the shaft trails behind the tip
needle.add(shaft);
needle.add(new THREE.Mesh(new THREE.SphereGeometry(1.8, 16, 12), new THREE.MeshBasicMaterial({ color: 0x9fd8ff })));
needle.visible = false;
live.add(needle);

function b64ToArray(b64, Type) {
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Type(bytes.buffer);
}

const v3 = (a) => new THREE.Vector3(a[0], a[1], a[2]);

function tube(a, b, radius, color, opacity = 1.0) {
  const dir = new THREE.Vector3().subVectors(b, a);
  const m = new THREE.Mesh(new THREE.CylinderGeometry(radius, radius, dir.length(), 10),
    new THREE.MeshBasicMaterial({ color, transparent: opacity < 1, opacity }));
  m.position.copy(a).addScaledVector(dir, 0.5);
  m.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), dir.clone().normalize());
  return m;
}

function clear(group) {
  for (const c of [...group.children]) { group.remove(c); c.geometry?.dispose?.(); }
}

let sceneDoc = null;

function loadScene(doc) {
  sceneDoc = doc;
  clear(organs); clear(plate); clear(pathsGroup);
  const legend = [];
  for (const m of doc.meshes) {
    const geom = new THREE.BufferGeometry();
    geom.setAttribute('position', new THREE.BufferAttribute(b64ToArray(m.vertices_b64, Float32Array), 3));
    geom.setIndex(new THREE.BufferAttribute(b64ToArray(m.faces_b64, Uint32Array), 1));
    geom.computeVertexNormals();
    const [r, g, b, a] = m.colour_rgba;
    // Lambert shading: a fraction of the cost of PBR per pixel, enough to read shapes
    const mat = new THREE.MeshLambertMaterial({ color: new THREE.Color(r / 255, g / 255, b / 255),
      transparent: a < 255, opacity: a / 255, depthWrite: a >= 255 });
    const mesh = new THREE.Mesh(geom, mat);
    mesh.name = m.name;
    if (m.xr_faces_b64) {  // the headset's lighter copy (xr.js swaps it in for the session)
      const xg = new THREE.BufferGeometry();
      xg.setAttribute('position', new THREE.BufferAttribute(b64ToArray(m.xr_vertices_b64, Float32Array), 3));
      xg.setIndex(new THREE.BufferAttribute(b64ToArray(m.xr_faces_b64, Uint32Array), 1));
      xg.computeVertexNormals();
      mesh.userData.xrGeometry = xg;
    }
    organs.add(mesh);
    legend.push(`<span><i style="background:rgb(${r},${g},${b})"></i>${m.name}</span>`);
  }
  $('legend').innerHTML = legend.join('');
  if (doc.template) {
    const t = doc.template;
    const pts = new Float32Array(t.holes.length * 3);
    t.holes.forEach((h, i) => pts.set(h.entry_mm, 3 * i));
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(pts, 3));
    plate.add(new THREE.Points(g, new THREE.PointsMaterial({ color: 0xd0d0d0, size: 1.6 })));
    // the plate: a translucent slab from the entry face, thickness along the needle axis
    const box = new THREE.Box3().setFromBufferAttribute(g.attributes.position);
    const size = box.getSize(new THREE.Vector3()), centre = box.getCenter(new THREE.Vector3());
    const slab = new THREE.Mesh(new THREE.BoxGeometry(size.x + 2 * t.pitch_mm, size.y + 2 * t.pitch_mm, t.thickness_mm),
      new THREE.MeshBasicMaterial({ color: 0x6080a0, transparent: true, opacity: 0.18, depthWrite: false }));
    slab.position.copy(centre).addScaledVector(v3(t.needle_axis), t.thickness_mm / 2);
    plate.add(slab);
    state.holes = t.holes.length;
  }
  for (const p of doc.paths || []) {
    const last = p.targets[p.targets.length - 1];
    pathsGroup.add(tube(v3(p.entry_mm), v3(last.point_mm), 0.35, 0x8090a0, 0.6));
    for (const t of p.targets) {
      const s = new THREE.Mesh(new THREE.SphereGeometry(0.9, 10, 8), new THREE.MeshBasicMaterial({ color: 0xb0b8c0 }));
      s.position.copy(v3(t.point_mm));
      pathsGroup.add(s);
    }
  }
  state.paths = (doc.paths || []).length;
  if (doc.registration) setRegistration(doc.registration);
  // frame the organs
  const bb = new THREE.Box3().setFromObject(organs);
  const c = bb.getCenter(new THREE.Vector3());
  const r = bb.getSize(new THREE.Vector3()).length();
  controls.target.copy(c);
  camera.position.set(c.x + 0.35 * r, c.y - 0.55 * r, c.z - 0.75 * r);
  controls.update();
  state.meshNames = doc.meshes.map((m) => m.name);
  staticDirty = true;
  state.sceneLoaded = true;
}

let lastRobot = null;

function setRegistration(reg) {
  state.registration = { rotation: reg.rotation, translation_mm: reg.translation_mm };
  if (lastRobot) showRobot(lastRobot);  // the needle's place in the plan frame moved with the patient
  $('registration').textContent = `Registration: ${reg.source || 'live'}` +
    (reg.fre_mm !== undefined ? `, FRE ${reg.fre_mm.toFixed(2)} mm` : '');
}

let pendingAck = null;

function showSelection(sel) {
  clear(selectedGroup);
  if (!sel.active) {
    state.selection = { name: null, active: false };
    $('selection').textContent = 'none'; $('target').textContent = '';
    return;
  }
  const name = `${sel.hole}${sel.depth_index}`;
  const target = v3(sel.target_mm);
  const axis = v3(sel.needle_axis).normalize();
  const path = (sceneDoc?.paths || []).find((p) => p.hole === sel.hole);
  const entry = path ? v3(path.entry_mm) : target.clone().addScaledVector(axis, -80);
  selectedGroup.add(tube(entry, target, 0.9, 0xff4040));
  const dot = new THREE.Mesh(new THREE.SphereGeometry(2.6, 20, 14), new THREE.MeshBasicMaterial({ color: 0x40ff70 }));
  dot.position.copy(target);
  selectedGroup.add(dot);
  state.selection = { name, active: true, target_mm: sel.target_mm, time_s: sel.time_s };
  $('selection').textContent = name;
  $('target').textContent = `at (${sel.target_mm.map((x) => x.toFixed(1)).join(', ')}) mm plan`;
  pendingAck = { type: 'ack', topic: 'plan_active', name, time_s: sel.time_s };
}

function rotvecToQuaternion(rv) {
  const angle = Math.hypot(rv[0], rv[1], rv[2]);
  if (angle < 1e-12) return new THREE.Quaternion();
  return new THREE.Quaternion().setFromAxisAngle(new THREE.Vector3(rv[0] / angle, rv[1] / angle, rv[2] / angle), angle);
}

function showRobot(rs) {
  lastRobot = rs;
  const reg = state.registration;
  const p = rs.tcp_pose;
  const base = new THREE.Vector3(p[0] * 1000, p[1] * 1000, p[2] * 1000);  // m -> mm
  let pos = base, q = rotvecToQuaternion(p.slice(3));
  if (reg) {  // base -> plan: R^T (x - t)
    const r = reg.rotation;
    const m = new THREE.Matrix4().set(r[0][0], r[0][1], r[0][2], 0, r[1][0], r[1][1], r[1][2], 0,
                                      r[2][0], r[2][1], r[2][2], 0, 0, 0, 0, 1);
    const inv = m.clone().transpose();
    pos = base.clone().sub(v3(reg.translation_mm)).applyMatrix4(inv);
    q = new THREE.Quaternion().setFromRotationMatrix(inv).multiply(q);
  }
  needle.position.copy(pos);
  needle.quaternion.copy(q);
  needle.visible = !!reg;  // without a registration the TCP has no place in the plan frame
  state.tcpPlanMm = reg ? [pos.x, pos.y, pos.z] : null;
  $('tcp').textContent = `TCP: ${p.slice(0, 3).map((x) => (x * 1000).toFixed(1)).join(', ')} mm base` +
    (rs.correction_mm ? `, correction ${Math.hypot(...rs.correction_mm).toFixed(2)} mm` : '');
}

function showSafety(s) {
  state.safety = s.state;
  const el = $('safety');
  el.textContent = s.state.toUpperCase();
  el.className = s.state;
  $('reason').textContent = s.reason || '';
}

function onEnvelope(env) {
  const receivedS = wallNow();
  handle(env);
  if (pendingAck) {  // hop stamps for the bench: bridge's Zenoh callback, this handler
    pendingAck.bridge_s = env.bridge_time_s;
    pendingAck.received_s = receivedS;
  }
  if (xrActive) {  // the headset's frame loop draws it, and acknowledges after the frame that did
    if (pendingAck) { app.queueXrAck(pendingAck); pendingAck = null; }
    return;
  }
  drawNow();
  if (pendingAck && ws && ws.readyState === WebSocket.OPEN) {
    // shown_s: the selection's pixels exist.  Reading one pixel back is a true sync point (gl.finish()
    // is not: Chromium may return before a software rasteriser has run).  frame_s: the browser has
    // produced its next frame with it (a task queued from the next animation-frame callback).
    const ack = pendingAck;
    pendingAck = null;
    const gl = liveRenderer.getContext();
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, onePixel);
    ack.shown_s = wallNow();
    requestAnimationFrame(() => setTimeout(() => {
      ack.frame_s = wallNow();
      if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(ack));
    }, 0));
  }
}

const wallNow = () => (performance.timeOrigin + performance.now()) / 1000;
const onePixel = new Uint8Array(4);

function handle(env) {
  const { topic, data } = env;
  if (topic === 'scene') { loadScene(data); return; }
  if (topic === 'scene_error') { state.errors.push(data.message); $('status').textContent = data.message; return; }
  if (env.bridge_time_s !== undefined) {
    if (lastTime[topic] !== undefined && env.bridge_time_s < lastTime[topic]) return;  // older than shown
    lastTime[topic] = env.bridge_time_s;
  }
  if (topic === 'plan_active') showSelection(data);
  else if (topic === 'robot_state') showRobot(data);
  else if (topic === 'safety_state') showSafety(data);
  else if (topic === 'registration_live') setRegistration({ ...data, source: 'live' });
}

let ws = null;
function connect() {
  ws = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`);
  ws.onopen = () => { state.connected = true; $('status').textContent = 'connected'; };
  ws.onclose = () => { state.connected = false; $('status').textContent = 'disconnected, retrying'; setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    try { onEnvelope(JSON.parse(ev.data)); } catch (e) { state.errors.push(String(e)); console.error(e); }
  };
}
connect();

// Render on demand: a frame when something changed (data, camera), not continuously.  A live
// message is drawn at once, inside its handler, so that it never waits behind a frame in progress.
let framePending = false;
function drawNow() {
  if (staticDirty) {
    renderer.render(scene, camera);
    staticDirty = false;
    state.staticDraws = (state.staticDraws || 0) + 1;
  }
  liveRenderer.render(live, camera);
  state.frames++;
}
function requestDraw() {
  if (framePending || xrActive) return;
  framePending = true;
  requestAnimationFrame(() => { framePending = false; drawNow(); });
}
controls.addEventListener('change', () => { staticDirty = true; requestDraw(); });
window.arDraw = drawNow;  // for the benchmark and tests: one synchronous frame

window.addEventListener('resize', () => {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
  liveRenderer.setSize(window.innerWidth, window.innerHeight);
  staticDirty = true;
  requestDraw();
});

// Immersive AR (perception/ar/static/xr.js): the same objects in a headset.  ?xr=emulate installs the
// vendored IWER emulator first (tests, benchmarks, development without a headset).
const app = {
  state,
  groups: { organs, plate, pathsGroup, selectedGroup, needle, staticScene: scene, liveScene: live },
  organCentre: () => new THREE.Box3().setFromObject(organs).getCenter(new THREE.Vector3()),
  sendAck: (ack) => { if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(ack)); },
  onXrChange: (active) => {
    xrActive = active;
    // the headset shows the XR layer only; the desktop canvases would cost compositing for nothing
    for (const r of [renderer, liveRenderer]) r.domElement.style.display = active ? 'none' : '';
    if (!active) { staticDirty = true; requestDraw(); }
  },
  queueXrAck: () => {},
};
window.arApp = app;  // tests and benchmarks inspect the groups
(async () => {
  try {
    if (new URLSearchParams(location.search).get('xr') === 'emulate') {
      const { XRDevice, metaQuest3 } = await import('./iwer/iwer.module.js');
      // mono, no lens visibility mask: the emulator's frame is the app's frame, nothing drawn over it
      const device = new XRDevice(metaQuest3, { stereoEnabled: false, visibilityMask: null });
      device.installRuntime({ forceInstall: true });
      state.xrEmulated = device.name || 'IWER';
    }
    const { initXr } = await import('./xr.js');
    initXr(app);
  } catch (e) {
    state.errors.push(`xr: ${e}`);
    console.error(e);
  }
})();
