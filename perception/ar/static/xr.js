// Immersive AR (WebXR) mode of the AR view: the same organs, plate, paths, selection and needle,
// placed in the room by an anchor the user sets and refined from the registration.
//
// Placement, from a plan point p (mm) to the headset's reference space (m):
//   with a registration (plan -> robot base: R, t):  A * N * S * B * [R t] p
//       the anchor marks the robot base; B turns base z (up) into XR y (up)
//   without one:                                     A * N * S * F * (p - c)
//       the anchor marks the organs' centre c; F turns plan -y (anterior, up for a supine patient) up
// A: the anchor's pose (hit-test hit, else 0.6 m along the controller / gaze ray, else in front of
// the viewer at start), tracked by the WebXR anchors feature where the headset has it; N: manual
// alignment (nudge: thumbsticks, or arXr.nudge); S: mm -> m.
//
// Every XR frame draws the whole scene (one framebuffer: the desktop view's two-layer trick does
// not apply).  A selection that arrived since the last frame is acknowledged after the frame that
// drew it, with its pixels read back (a sync point), so the bench measures selection -> XR frame.
// Status (safety state, selection, STOP) is a head-locked panel drawn into the frame: readable on
// any headset, with or without DOM overlay.
import * as THREE from 'three';

const PLACE_DISTANCE_M = 0.6;   // ray placement when there is no surface hit
const NUDGE_MM_PER_FRAME = 1.0; // thumbstick at full deflection
const NUDGE_DEG_PER_FRAME = 0.5;
const HUD_W = 512, HUD_H = 192;

export function initXr(app) {
  const { state } = app;
  const xr = state.xr = {
    supported: false, active: false, frames: 0, anchor: null, placement: null, hitTest: false,
    anchorsFeature: false, lastFrame: null, errors: [], nudge: { x_mm: 0, y_mm: 0, z_mm: 0, yaw_deg: 0 },
  };
  let renderer = null, session = null, refSpace = null, viewerSpace = null, hitSource = null;
  let xrAnchor = null;            // WebXR anchor, when the feature is there
  let anchorMatrix = null;        // THREE.Matrix4, metres, reference space
  let lastHit = null;             // latest hit-test pose matrix
  let lastViewer = null;          // latest viewer pose matrix
  let placeRequest = null;        // {matrix, how} set by select / arXr.place, applied in the frame
  const queuedAcks = [];

  const xrScene = new THREE.Scene();
  xrScene.add(new THREE.HemisphereLight(0xffffff, 0x303040, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 1.4);
  sun.position.set(0.3, 1.0, 0.5);
  xrScene.add(sun);
  const world = new THREE.Group();  // organs, plate, paths
  world.matrixAutoUpdate = false;
  xrScene.add(world);
  // the selection and the needle: drawn after a depth clear, over the organs, as on the desktop view
  const liveScene = new THREE.Scene();
  liveScene.add(new THREE.HemisphereLight(0xffffff, 0x303040, 1.6));
  const liveWorld = new THREE.Group();
  liveWorld.matrixAutoUpdate = false;
  liveScene.add(liveWorld);
  const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 20);
  xrScene.add(camera);
  const reticle = new THREE.Mesh(new THREE.RingGeometry(0.03, 0.04, 32).rotateX(-Math.PI / 2),
                                 new THREE.MeshBasicMaterial({ color: 0xffffff }));
  reticle.matrixAutoUpdate = false;
  reticle.visible = false;
  xrScene.add(reticle);

  // head-locked status panel
  const hudCanvas = document.createElement('canvas');
  hudCanvas.width = HUD_W; hudCanvas.height = HUD_H;
  const hudTexture = new THREE.CanvasTexture(hudCanvas);
  const hud = new THREE.Mesh(new THREE.PlaneGeometry(0.24, 0.09),
    new THREE.MeshBasicMaterial({ map: hudTexture, transparent: true, depthTest: false, depthWrite: false }));
  hud.position.set(-0.07, -0.07, -0.5);  // lower left of the view, half a metre ahead
  hud.renderOrder = 10;
  camera.add(hud);
  let hudText = '';

  function drawHud() {
    const safety = state.safety || '-';
    const sel = state.selection && state.selection.active ? state.selection.name : 'none';
    const stopped = safety === 'stopped';
    const hint = xr.anchor ? `anchor: ${xr.anchor}, ${xr.placement}` : 'select to place the scene';
    const text = `${safety}|${sel}|${hint}`;
    if (text === hudText) return;
    hudText = text;
    const g = hudCanvas.getContext('2d');
    g.clearRect(0, 0, HUD_W, HUD_H);
    g.fillStyle = 'rgba(0,0,0,0.6)'; g.fillRect(0, 0, HUD_W, HUD_H);
    const colours = { idle: '#607080', armed: '#c08a10', moving: '#2a9a40', stopped: '#c02020' };
    g.fillStyle = colours[safety] || '#555'; g.fillRect(12, 12, 230, 70);
    g.fillStyle = '#fff'; g.font = 'bold 44px sans-serif'; g.textBaseline = 'middle';
    g.fillText(stopped ? 'STOP' : safety.toUpperCase(), 24, 48);
    g.fillStyle = '#40ff70'; g.font = 'bold 52px sans-serif';
    g.fillText(sel, 262, 48);
    g.fillStyle = '#e8e8e8'; g.font = '26px sans-serif';
    g.fillText(hint, 16, 130);
    if (stopped) { g.strokeStyle = '#ff3030'; g.lineWidth = 10; g.strokeRect(5, 5, HUD_W - 10, HUD_H - 10); }
    hudTexture.needsUpdate = true;
    xr.hud = { safety, selection: sel, stop: stopped, hint };
  }

  // plan (mm) -> anchor frame (m)
  function placementMatrix() {
    const s = new THREE.Matrix4().makeScale(0.001, 0.001, 0.001);
    const n = new THREE.Matrix4().makeRotationY(THREE.MathUtils.degToRad(xr.nudge.yaw_deg))
      .setPosition(xr.nudge.x_mm / 1000, xr.nudge.y_mm / 1000, xr.nudge.z_mm / 1000);
    const reg = state.registration;
    let m;
    if (reg) {
      const r = reg.rotation, t = reg.translation_mm;
      const planToBase = new THREE.Matrix4().set(r[0][0], r[0][1], r[0][2], t[0], r[1][0], r[1][1], r[1][2], t[1],
                                                 r[2][0], r[2][1], r[2][2], t[2], 0, 0, 0, 1);
      m = new THREE.Matrix4().makeRotationX(-Math.PI / 2).multiply(planToBase);
      xr.placement = 'registration';
    } else {
      const c = app.organCentre();
      m = new THREE.Matrix4().makeRotationX(Math.PI).multiply(new THREE.Matrix4().makeTranslation(-c.x, -c.y, -c.z));
      xr.placement = 'organs';
    }
    return n.multiply(s).multiply(m);
  }

  function yawOnly(matrix) {
    // keep the anchor upright: position and heading only
    const p = new THREE.Vector3(), q = new THREE.Quaternion(), sc = new THREE.Vector3();
    matrix.decompose(p, q, sc);
    const fwd = new THREE.Vector3(0, 0, -1).applyQuaternion(q);
    const yaw = Math.atan2(-fwd.x, -fwd.z);
    return new THREE.Matrix4().makeRotationY(yaw).setPosition(p);
  }

  function rayPoint(matrix, distance) {
    const m = yawOnly(matrix);
    const p = new THREE.Vector3(0, 0, -distance).applyMatrix4(matrix);
    return m.setPosition(p);
  }

  function onSelect(event) {
    let how = 'ray', m;
    if (lastHit) { m = yawOnly(lastHit); how = 'hit-test'; }
    else {
      const pose = event.frame.getPose(event.inputSource.targetRaySpace, refSpace);
      if (!pose) return;
      m = rayPoint(new THREE.Matrix4().fromArray(pose.transform.matrix), PLACE_DISTANCE_M);
    }
    placeRequest = { matrix: m, how, frame: event.frame };
  }

  function setAnchor(m, how, frame) {
    anchorMatrix = m;
    xr.anchor = how;
    xrAnchor = null;
    if (frame && frame.createAnchor) {
      const p = new THREE.Vector3(), q = new THREE.Quaternion(), sc = new THREE.Vector3();
      m.decompose(p, q, sc);
      frame.createAnchor(new XRRigidTransform({ x: p.x, y: p.y, z: p.z }, { x: q.x, y: q.y, z: q.z, w: q.w }), refSpace)
        .then((a) => { xrAnchor = a; xr.anchorsFeature = true; })
        .catch((e) => xr.errors.push(`anchor: ${e}`));
    }
  }

  function applyGamepads(frame) {
    for (const src of session.inputSources) {
      const gp = src.gamepad;
      if (!gp || gp.axes.length < 4) continue;
      const ax = gp.axes[2], ay = gp.axes[3];
      if (Math.abs(ax) < 0.15 && Math.abs(ay) < 0.15) continue;
      const squeeze = gp.buttons[1] && gp.buttons[1].pressed;
      if (src.handedness === 'right' && !squeeze) { xr.nudge.x_mm += NUDGE_MM_PER_FRAME * ax; xr.nudge.z_mm += NUDGE_MM_PER_FRAME * ay; }
      else if (src.handedness === 'right') { xr.nudge.yaw_deg += NUDGE_DEG_PER_FRAME * ax; }
      else { xr.nudge.y_mm -= NUDGE_MM_PER_FRAME * ay; }
    }
  }

  const onePixel = new Uint8Array(4);
  const wallNow = () => (performance.timeOrigin + performance.now()) / 1000;

  function onFrame(time, frame) {
    if (!frame) return;
    const frameStartS = wallNow();
    const acks = queuedAcks.splice(0);  // selections handled before this frame began
    const viewer = frame.getViewerPose(refSpace);
    if (viewer) {
      lastViewer = new THREE.Matrix4().fromArray(viewer.transform.matrix);
      // a mono device (IWER's mono mode, a phone) may still report a right view with a zero-width
      // viewport; three.js would draw every object into it too: keep the objects to the left camera
      const layer = session.renderState.baseLayer;
      const mono = viewer.views.length === 2 && layer && layer.getViewport(viewer.views[1]).width === 0;
      if (mono !== xr.mono) { xr.mono = mono; if (mono) camera.layers.disableAll(); else camera.layers.set(0); }
      if (mono) for (const w of [world, liveWorld, camera]) w.traverse((o) => o.layers.enable(1));
    }
    lastHit = null;
    if (hitSource) {
      const hits = frame.getHitTestResults(hitSource);
      if (hits.length) {
        const pose = hits[0].getPose(refSpace);
        if (pose) lastHit = new THREE.Matrix4().fromArray(pose.transform.matrix);
      }
    }
    reticle.visible = !!lastHit && !anchorMatrix;
    if (lastHit) reticle.matrix.copy(lastHit);
    if (placeRequest) { setAnchor(placeRequest.matrix, placeRequest.how, frame); placeRequest = null; }
    if (!anchorMatrix && lastViewer) {
      // until the user places it: in front of the viewer, 0.3 m below the eyes
      const m = rayPoint(lastViewer, PLACE_DISTANCE_M);
      m.elements[13] -= 0.3;
      anchorMatrix = m;
      xr.anchor = null;
      xr.placement = null;
    }
    if (xrAnchor && frame.trackedAnchors && frame.trackedAnchors.has(xrAnchor)) {
      const pose = frame.getPose(xrAnchor.anchorSpace, refSpace);
      if (pose) anchorMatrix = new THREE.Matrix4().fromArray(pose.transform.matrix);
    }
    applyGamepads(frame);
    world.matrix.copy(anchorMatrix).multiply(placementMatrix());
    world.matrixWorldNeedsUpdate = true;
    liveWorld.matrix.copy(world.matrix);
    liveWorld.matrixWorldNeedsUpdate = true;
    drawHud();
    const t0 = performance.now();
    renderer.info.reset();
    renderer.clear();
    renderer.render(xrScene, camera);
    renderer.clearDepth();
    renderer.render(liveScene, camera);
    xr.frames++;
    const info = renderer.info.render;
    const drawMs = performance.now() - t0;
    xr.drawMs = xr.drawMs ? 0.9 * xr.drawMs + 0.1 * drawMs : drawMs;  // smoothed, for the status
    if (xr.lastFrameAt !== undefined) xr.intervalMs = time - xr.lastFrameAt;
    xr.lastFrameAt = time;
    const frameRecord = {
      n: xr.frames, time_s: wallNow(), triangles: info.triangles, draw_ms: drawMs,
      selection: state.selection && state.selection.active ? state.selection.name : null,
      meshes: app.groups.organs.children.filter((m) => m.visible).map((m) => m.name),
      needle: app.groups.needle.visible, hud: xr.hud, targetPixel: null,
    };
    if (acks.length || xr.probe) {
      // read the selected target's pixel back: a sync point, and proof that the frame shows it
      const gl = renderer.getContext();
      let px = 0, py = 0;
      const dot = app.groups.selectedGroup.children.find((c) => c.geometry && c.geometry.type === 'SphereGeometry');
      const cams = renderer.xr.getCamera().cameras;
      if (dot && cams.length) {
        const v = new THREE.Vector3().setFromMatrixPosition(dot.matrixWorld).project(cams[0]);
        const vp = cams[0].viewport;
        px = Math.round(vp.x + (v.x + 1) / 2 * vp.z);
        py = Math.round(vp.y + (v.y + 1) / 2 * vp.w);
        frameRecord.targetNdc = [v.x, v.y, v.z];
      }
      gl.readPixels(px, py, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, onePixel);
      frameRecord.targetPixel = Array.from(onePixel);
      const t = wallNow();
      for (const ack of acks) {
        app.sendAck({ ...ack, mode: 'xr', frame_start_s: frameStartS, shown_s: t, frame_s: t, xr_frame: xr.frames });
      }
    }
    xr.lastFrame = frameRecord;
  }

  // points are sized in scene units at unit distance: the template's holes (1.6 mm) must shrink with
  // the world's mm -> m scale, or each would cover hundreds of pixels
  function scalePoints(factor) {
    app.groups.plate.traverse((o) => { if (o.isPoints) o.material.size *= factor; });
  }

  function adopt() {
    // the scene's objects move into the XR world for the session, and back after
    const g = app.groups;
    scalePoints(0.001);
    for (const m of g.organs.children) {
      if (m.userData.xrGeometry) { m.userData.deskGeometry = m.geometry; m.geometry = m.userData.xrGeometry; }
    }
    world.add(g.organs, g.plate, g.pathsGroup);
    liveWorld.add(g.selectedGroup, g.needle);
  }

  function release() {
    const g = app.groups;
    scalePoints(1000);
    for (const m of g.organs.children) if (m.userData.deskGeometry) m.geometry = m.userData.deskGeometry;
    g.staticScene.add(g.organs, g.plate, g.pathsGroup);
    g.liveScene.add(g.selectedGroup, g.needle);
  }

  async function enter() {
    if (session) return true;
    if (!navigator.xr) throw new Error('WebXR is not available in this browser (a secure context is needed: https)');
    renderer = new THREE.WebGLRenderer({ antialias: false, alpha: true });
    renderer.setPixelRatio(state.software ? 0.5 : (window.devicePixelRatio || 1));
    renderer.setSize(window.innerWidth, window.innerHeight);
    renderer.xr.enabled = true;
    renderer.autoClear = false;  // two passes a frame: scene, then the live objects over it
    renderer.info.autoReset = false;  // count both passes
    renderer.xr.setReferenceSpaceType('local');
    // software WebGL pays per pixel: the XR framebuffer at the desktop view's half resolution there.
    // ?xrscale=F overrides (benchmarks compare).  A headset honours the factor; IWER ignores it and
    // sizes its canvas to the window, so in the emulator the canvas is resized after the session starts.
    const scaleParam = parseFloat(new URLSearchParams(location.search).get('xrscale'));
    const fbScale = scaleParam > 0 && scaleParam <= 1 ? scaleParam : (state.software ? 0.5 : 1.0);
    renderer.xr.setFramebufferScaleFactor(fbScale);
    xr.framebufferScale = fbScale;
    const overlay = document.getElementById('hud');
    session = await navigator.xr.requestSession('immersive-ar', {
      requiredFeatures: ['local'],
      optionalFeatures: ['hit-test', 'anchors', 'dom-overlay'],
      domOverlay: overlay ? { root: overlay } : undefined,
    });
    session.addEventListener('end', onEnd);
    session.addEventListener('select', onSelect);
    await renderer.xr.setSession(session);
    if (state.xrEmulated && fbScale < 1) {
      const c = renderer.domElement;
      c.width = Math.max(1, Math.round(window.innerWidth * fbScale));
      c.height = Math.max(1, Math.round(window.innerHeight * fbScale));
    }
    xr.framebuffer = [renderer.getContext().drawingBufferWidth, renderer.getContext().drawingBufferHeight];
    refSpace = renderer.xr.getReferenceSpace();
    viewerSpace = await session.requestReferenceSpace('viewer');
    try {
      hitSource = await session.requestHitTestSource({ space: viewerSpace });
      xr.hitTest = true;
    } catch (e) {
      hitSource = null;  // no surface detection on this device: ray placement
      xr.hitTest = false;
    }
    adopt();
    xr.emulated = !!state.xrEmulated;
    xr.active = true;
    app.onXrChange(true);
    renderer.setAnimationLoop(onFrame);
    return true;
  }

  function onEnd() {
    if (renderer) { renderer.setAnimationLoop(null); renderer.dispose(); renderer.domElement.remove(); }
    release();
    session = null; renderer = null; hitSource = null; xrAnchor = null; anchorMatrix = null;
    xr.active = false; xr.anchor = null;
    app.onXrChange(false);
  }

  async function exit() { if (session) await session.end(); }

  // the ack of a selection drawn by the desktop code path waits for the next XR frame instead
  app.queueXrAck = (ack) => queuedAcks.push(ack);

  window.arXr = {
    enter, exit,
    // place the anchor: {position: [x, y, z] m, yaw_deg} in the reference space; default = in front
    place: (p) => {
      const m = new THREE.Matrix4().makeRotationY(THREE.MathUtils.degToRad((p && p.yaw_deg) || 0));
      if (p && p.position) m.setPosition(p.position[0], p.position[1], p.position[2]);
      else if (lastViewer) m.copy(rayPoint(lastViewer, PLACE_DISTANCE_M));
      placeRequest = { matrix: m, how: 'manual', frame: null };
    },
    nudge: (d) => {
      for (const k of ['x_mm', 'y_mm', 'z_mm', 'yaw_deg']) xr.nudge[k] += (d && d[k]) || 0;
    },
  };

  const button = document.getElementById('enter-ar');
  if (navigator.xr && navigator.xr.isSessionSupported) {
    navigator.xr.isSessionSupported('immersive-ar').then((ok) => {
      xr.supported = ok;
      if (button && ok) {
        button.hidden = false;
        button.onclick = () => enter().catch((e) => { xr.errors.push(String(e)); button.textContent = `AR failed: ${e}`; });
      }
    }).catch((e) => xr.errors.push(String(e)));
  }
  xr.ready = true;
}
