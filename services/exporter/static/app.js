// The live viewer: fused users, markers, rigid bodies and the sensors in 3-D, from the
// exporter's v1 API (docs/exporter.md, "Viewer").
//
// World frame: the main sensor's Kinect camera space, metres: +x to the sensor's left, +y up,
// +z away from the sensor; right-handed like three.js, so positions are drawn as they come.
// Quaternions on the wire are (w, x, y, z); three.js takes (x, y, z, w).
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

// The Kinect v2 skeleton (fusionkit.skeleton BONES, by name; tests/browser checks the list).
const BONES = [
  ['SpineBase', 'SpineMid'], ['SpineShoulder', 'Neck'], ['Neck', 'Head'],
  ['SpineShoulder', 'ShoulderLeft'], ['ShoulderLeft', 'ElbowLeft'], ['ElbowLeft', 'WristLeft'],
  ['WristLeft', 'HandLeft'], ['SpineShoulder', 'ShoulderRight'], ['ShoulderRight', 'ElbowRight'],
  ['ElbowRight', 'WristRight'], ['WristRight', 'HandRight'], ['SpineBase', 'HipLeft'],
  ['HipLeft', 'KneeLeft'], ['KneeLeft', 'AnkleLeft'], ['AnkleLeft', 'FootLeft'],
  ['SpineBase', 'HipRight'], ['HipRight', 'KneeRight'], ['KneeRight', 'AnkleRight'],
  ['AnkleRight', 'FootRight'], ['SpineMid', 'SpineShoulder'], ['HandLeft', 'HandTipLeft'],
  ['WristLeft', 'ThumbLeft'], ['HandRight', 'HandTipRight'], ['WristRight', 'ThumbRight'],
];

// Kinect v2 depth camera field of view (degrees), for the sensor frusta.
const FOV_H_DEG = 70.6;
const FOV_V_DEG = 60.0;
const FRUSTUM_DEPTH_M = 0.6;
const STATUS_COLORS = {
  registered: 0x3fbf5f, converging: 0xe0a030, stale: 0xa080e0, unregistered: 0xe0503c,
};
const POLL_MS = { health: 1000, registration: 2000, captures: 2000 };
const RECONNECT_MS = [250, 500, 1000, 2000, 4000];

// The joints' colour scale: hue 120 deg (green) at <= ERR_GOOD_CM, falling linearly to
// 0 deg (red) at >= ERR_BAD_CM (yellow at 6 cm); grey where there is no prediction.
const ERR_GOOD_CM = 2;
const ERR_BAD_CM = 10;
function errorColor(errorCm, out = new THREE.Color()) {
  if (errorCm === null || errorCm === undefined || !Number.isFinite(errorCm)) {
    return out.set(0x9098a8);
  }
  // h = 120 * (1 - clamp((e - good) / (bad - good), 0, 1))
  const f = THREE.MathUtils.clamp((errorCm - ERR_GOOD_CM) / (ERR_BAD_CM - ERR_GOOD_CM), 0, 1);
  return out.setHSL((120 * (1 - f)) / 360, 0.6, 0.5, THREE.SRGBColorSpace);
}

// ---- scene -------------------------------------------------------------------------------
const view = document.getElementById('view');
const stateEl = document.getElementById('viewer-state');
// Milestones (performance.now(), ms since navigation) for tests and for a slow machine's log.
stateEl.dataset.tApp = Math.round(performance.now());
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
view.appendChild(renderer.domElement);

const scene = new THREE.Scene();
scene.background = new THREE.Color(0x15171c);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404050, 2.0));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(1, 3, -2);
scene.add(sun);

// Start behind and above the main sensor, looking along its optical axis (+z).
const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 60);
camera.position.set(0, 1.2, -2.0);
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.set(0, 0, 2.5);
controls.update();
let userMovedCamera = false;
controls.addEventListener('start', () => { userMovedCamera = true; });
// Draw only when something changed (a frame, the orbit, a toggle): software WebGL on a
// small machine should not spend a core on redrawing a still picture.
let dirty = true;
const redraw = () => { dirty = true; };
controls.addEventListener('change', redraw);

// The panel covers the right of the window: centre the view in the part left of it.
const panelEl = document.getElementById('panel');
function fitView() {
  const w = window.innerWidth; const h = window.innerHeight;
  renderer.setSize(w, h);
  camera.aspect = w / h;
  camera.setViewOffset(w, h, (panelEl.offsetWidth + 8) / 2, 0, w, h);
  camera.updateProjectionMatrix();
  redraw();
}
fitView();
window.addEventListener('resize', fitView);

const floor = new THREE.GridHelper(10, 20, 0x505868, 0x2c3038);
floor.position.set(0, -1.0, 2.5);
scene.add(floor);
scene.add(new THREE.AxesHelper(0.3)); // the world origin: the main sensor

const layers = {
  users: new THREE.Group(), markers: new THREE.Group(), rigid: new THREE.Group(),
  sensors: new THREE.Group(),
};
Object.values(layers).forEach((g) => scene.add(g));
for (const [id, layer] of [['show-users', 'users'], ['show-sensors', 'sensors'],
  ['show-markers', 'markers'], ['show-rigid', 'rigid']]) {
  const box = document.getElementById(id);
  layers[layer].visible = box.checked;
  box.addEventListener('change', () => { layers[layer].visible = box.checked; redraw(); });
}

const jointGeometry = new THREE.SphereGeometry(0.03, 16, 12);
const markerGeometry = new THREE.SphereGeometry(0.02, 12, 8);
const boneGeometry = new THREE.CylinderGeometry(0.012, 0.012, 1, 8); // along +y, height 1
// Bones tell users apart: one of these light, cool colours per user id (never green or red,
// which are the error scale's).
const USER_COLORS = [0xc8ccd4, 0x9ec5ff, 0xd0b0ff, 0xa8e0e8, 0xf0d8b0, 0x8fa8d8];
const Y_AXIS = new THREE.Vector3(0, 1, 0);

// One user's drawing: 25 joint spheres and 24 bone cylinders, reused frame to frame.
function makeUserFigure(userId) {
  const group = new THREE.Group();
  const boneMaterial = new THREE.MeshLambertMaterial({
    color: USER_COLORS[userId % USER_COLORS.length] });
  const joints = new Map();
  for (const [a, b] of BONES) {
    for (const name of [a, b]) {
      if (!joints.has(name)) {
        const m = new THREE.Mesh(jointGeometry, new THREE.MeshLambertMaterial());
        joints.set(name, m);
        group.add(m);
      }
    }
  }
  const bones = BONES.map(() => {
    const m = new THREE.Mesh(boneGeometry, boneMaterial);
    group.add(m);
    return m;
  });
  return { group, joints, bones };
}

// Place a unit cylinder between two points: scale its height, turn +y onto the bone.
const _dir = new THREE.Vector3();
function placeBone(mesh, from, to) {
  _dir.subVectors(to, from);
  const length = _dir.length();
  mesh.visible = length > 1e-6;
  if (!mesh.visible) return;
  mesh.position.addVectors(from, to).multiplyScalar(0.5);
  mesh.quaternion.setFromUnitVectors(Y_AXIS, _dir.divideScalar(length));
  mesh.scale.set(1, length, 1);
}

const figures = new Map(); // user_id -> figure
function drawUsers(users) {
  const seen = new Set();
  for (const user of users) {
    seen.add(user.user_id);
    let fig = figures.get(user.user_id);
    if (!fig) {
      fig = makeUserFigure(user.user_id);
      figures.set(user.user_id, fig);
      layers.users.add(fig.group);
    }
    for (const [name, mesh] of fig.joints) {
      const j = user.joints[name];
      mesh.visible = Boolean(j && j.position);
      if (!mesh.visible) continue;
      mesh.position.fromArray(j.position);
      errorColor(j.error_cm, mesh.material.color);
    }
    BONES.forEach(([a, b], i) => {
      const ja = fig.joints.get(a); const jb = fig.joints.get(b);
      if (ja.visible && jb.visible) placeBone(fig.bones[i], ja.position, jb.position);
      else fig.bones[i].visible = false;
    });
  }
  for (const [id, fig] of figures) {
    if (!seen.has(id)) { // gone: free its materials (the geometries are shared)
      layers.users.remove(fig.group);
      fig.group.traverse((o) => o.material?.dispose());
      figures.delete(id);
    }
  }
}

function fromWxyz(q, out = new THREE.Quaternion()) {
  return q && q.length === 4 ? out.set(q[1], q[2], q[3], q[0]).normalize() : out.identity();
}

// Markers and rigid bodies come and go every frame: their objects are pooled (made once,
// hidden when not needed) instead of made and dropped 30 times a second.
function pooled(layer, make, count) {
  while (layer.children.length < count) layer.add(make());
  layer.children.forEach((o, i) => { o.visible = i < count; });
  return layer.children;
}

function drawMarkers(markers) {
  const shown = (markers || []).filter((m) => m.position);
  const meshes = pooled(layers.markers, () => new THREE.Mesh(markerGeometry,
    new THREE.MeshLambertMaterial({ emissive: 0x202020 })), shown.length);
  shown.forEach((m, i) => {
    meshes[i].position.fromArray(m.position);
    errorColor(m.error_cm, meshes[i].material.color);
  });
}

function drawRigidBodies(bodies) {
  const shown = (bodies || []).filter((b) => b.position);
  // x red, y green, z blue
  const axes = pooled(layers.rigid, () => new THREE.AxesHelper(0.2), shown.length);
  shown.forEach((b, i) => {
    axes[i].position.fromArray(b.position);
    fromWxyz(b.orientation, axes[i].quaternion);
  });
}

// A sensor's frustum in its own camera space (apex at the origin, looking along +z), placed
// by its registration: p_world = R p_cam + t. One geometry for all.
const frustumGeometry = (() => {
  const x = Math.tan(THREE.MathUtils.degToRad(FOV_H_DEG / 2)) * FRUSTUM_DEPTH_M;
  const y = Math.tan(THREE.MathUtils.degToRad(FOV_V_DEG / 2)) * FRUSTUM_DEPTH_M;
  const z = FRUSTUM_DEPTH_M;
  const c = [[x, y, z], [-x, y, z], [-x, -y, z], [x, -y, z]];
  const pts = [];
  for (let i = 0; i < 4; i++) pts.push(0, 0, 0, ...c[i], ...c[i], ...c[(i + 1) % 4]);
  const geom = new THREE.BufferGeometry();
  geom.setAttribute('position', new THREE.Float32BufferAttribute(pts, 3));
  return geom;
})();

let drawnSensors = 0;
function drawSensors(entries) {
  const placed = entries.filter((s) => s.transform); // unregistered: no pose (panel only)
  const frusta = pooled(layers.sensors,
    () => new THREE.LineSegments(frustumGeometry, new THREE.LineBasicMaterial()), placed.length);
  placed.forEach((s, i) => {
    frusta[i].material.color.set(STATUS_COLORS[s.status] ?? 0x808080);
    frusta[i].position.fromArray(s.transform.translation);
    fromWxyz(s.transform.rotation, frusta[i].quaternion);
  });
  drawnSensors = placed.length;
  redraw();
}

// ---- the drawn users' screen box, for tests: CSS px in the viewport ------------------------
const _p = new THREE.Vector3();
function screenBox() {
  if (!layers.users.visible) return { n: 0, box: '' };
  const rect = renderer.domElement.getBoundingClientRect();
  let x0 = Infinity; let y0 = Infinity; let x1 = -Infinity; let y1 = -Infinity; let n = 0;
  for (const fig of figures.values()) {
    for (const mesh of fig.joints.values()) {
      if (!mesh.visible) continue;
      _p.copy(mesh.position).project(camera);
      if (_p.z < -1 || _p.z > 1) continue; // behind the camera or past the far plane
      const sx = rect.left + ((_p.x + 1) / 2) * rect.width;
      const sy = rect.top + ((1 - _p.y) / 2) * rect.height;
      x0 = Math.min(x0, sx); y0 = Math.min(y0, sy); x1 = Math.max(x1, sx); y1 = Math.max(y1, sy);
      n += 1;
    }
  }
  return { n, box: n ? [x0, y0, x1, y1].map((v) => Math.round(v)).join(',') : '' };
}

// Look at the users (the first time, and on the button): from the main sensor's side, turned
// FRAME_AZIMUTH_DEG about the vertical and raised FRAME_ELEVATION_DEG, far enough back that
// their bounding sphere fills FRAME_FILL of the view's height.
const FRAME_AZIMUTH_DEG = 35;
const FRAME_ELEVATION_DEG = 25;
const FRAME_FILL = 0.45;
function frameUsers() {
  const box = new THREE.Box3();
  for (const fig of figures.values()) {
    for (const m of fig.joints.values()) if (m.visible) box.expandByPoint(m.position);
  }
  if (box.isEmpty()) return false;
  const sphere = box.getBoundingSphere(new THREE.Sphere());
  // distance d with r / d = FRAME_FILL * tan(fov / 2)
  const d = sphere.radius / (FRAME_FILL * Math.tan(THREE.MathUtils.degToRad(camera.fov / 2)));
  const towardSensor = new THREE.Vector3(-sphere.center.x, 0, -sphere.center.z);
  if (towardSensor.lengthSq() < 1e-6) towardSensor.set(0, 0, -1);
  const az = THREE.MathUtils.degToRad(FRAME_AZIMUTH_DEG);
  const el = THREE.MathUtils.degToRad(FRAME_ELEVATION_DEG);
  towardSensor.normalize().applyAxisAngle(new THREE.Vector3(0, 1, 0), az);
  const offset = towardSensor.multiplyScalar(Math.cos(el)).setY(Math.sin(el)).multiplyScalar(d);
  controls.target.copy(sphere.center);
  camera.position.copy(sphere.center).add(offset);
  floor.position.set(sphere.center.x, box.min.y, sphere.center.z); // the feet stand on the grid
  controls.update();
  redraw();
  return true;
}
document.getElementById('frame-users').addEventListener('click', frameUsers);

// ---- the stream ----------------------------------------------------------------------------
// The newest message not yet drawn, as text: drop-old, and only the one drawn is parsed (a
// hidden tab, whose animation frames pause, parses nothing).
let latest = null;
let framesSeen = 0;
let badFrames = 0;
let framed = false;
const streamEl = document.getElementById('stream');

function setStream(state, ok) {
  streamEl.textContent = `stream: ${state}`;
  streamEl.className = ok ? 'good' : 'bad';
  stateEl.dataset.stream = state;
}

function connect(attempt = 0) {
  const url = new URL('api/v1/stream', window.location.href);
  url.protocol = url.protocol === 'https:' ? 'wss:' : 'ws:';
  const ws = new WebSocket(url);
  let opened = false;
  ws.onopen = () => {
    opened = true;
    setStream('live', true);
    stateEl.dataset.tOpen ??= Math.round(performance.now());
  };
  ws.onmessage = (ev) => {
    latest = ev.data;
    framesSeen += 1;
    stateEl.dataset.tFirstFrame ??= Math.round(performance.now());
  };
  // Reconnect after the exporter restarts, backing off while it is away.
  ws.onclose = () => {
    const next = opened ? 0 : Math.min(attempt + 1, RECONNECT_MS.length - 1);
    setStream(`reconnecting (${RECONNECT_MS[next]} ms)`, false);
    setTimeout(() => connect(next), RECONNECT_MS[next]);
  };
}

function showFrame(frame) {
  drawUsers(frame.users);
  drawMarkers(frame.markers);
  drawRigidBodies(frame.rigid_bodies);
  if (!framed && !userMovedCamera && frame.users.length) framed = frameUsers();
  setFields('fuser', {
    'rate': `${frame.rate_hz} Hz`,
    'delay': `${(frame.delay_ns / 1e6).toFixed(0)} ms`,
    'approach': `${frame.approach} / ${frame.data_model}`,
    'registered': frame.registered ? 'yes' : 'no (single user)',
    'users': frame.users.length,
    'seq': frame.seq,
    ...healthFields,
  });
  stateEl.dataset.seq = frame.seq;
}

function animate() {
  requestAnimationFrame(animate);
  if (latest !== null) {
    const text = latest;
    latest = null;
    dirty = true;
    // A message this page cannot draw (not JSON, not a v1 frame) is counted and skipped; the
    // next one is drawn as usual.
    try {
      const frame = JSON.parse(text);
      if (frame.type !== 'frame' || !Array.isArray(frame.users)) throw new Error('not a frame');
      showFrame(frame);
    } catch (e) {
      badFrames += 1;
      stateEl.dataset.badFrames = badFrames;
      if (badFrames <= 3) console.warn('viewer: message not drawn:', e, text.slice(0, 80));
    }
  }
  if (!dirty) return;
  dirty = false;
  renderer.render(scene, camera);
  stateEl.dataset.tFirstRender ??= Math.round(performance.now());
  const { n, box } = screenBox();
  stateEl.dataset.users = layers.users.visible ? figures.size : 0;
  if (n) stateEl.dataset.tFirstUser ??= Math.round(performance.now());
  stateEl.dataset.joints = n;
  stateEl.dataset.bbox = box;
  stateEl.dataset.frames = framesSeen;
  stateEl.dataset.sensors = drawnSensors;
  stateEl.dataset.markers = layers.markers.visible ? visibleCount(layers.markers) : 0;
  stateEl.dataset.rigidBodies = layers.rigid.visible ? visibleCount(layers.rigid) : 0;
}

function visibleCount(layer) {
  return layer.children.filter((o) => o.visible).length;
}

// ---- the side panel ------------------------------------------------------------------------
function setFields(id, fields) {
  const dl = document.getElementById(id);
  dl.replaceChildren(...Object.entries(fields).flatMap(([k, v]) => {
    const dt = document.createElement('dt'); dt.textContent = k;
    const dd = document.createElement('dd'); dd.textContent = String(v);
    return [dt, dd];
  }));
}

async function getJson(path, init) {
  const r = await fetch(new URL(path, window.location.href), init);
  const body = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(body.error || `${r.status} ${r.statusText}`);
  return body;
}

// Poll `path` every `ms`; a reply goes to `apply`, an error reply (e.g. 503 "no registrar
// answered") to `failed` with its message. An exporter that is away keeps the last view.
function poll(path, ms, apply, failed = () => {}) {
  const run = async () => {
    try { apply(await getJson(path)); } catch (e) {
      if (!(e instanceof TypeError)) failed(e.message); // TypeError: no connection
    }
    setTimeout(run, ms);
  };
  run();
}

// /api/v1/health: frame.output_age_ms (the fused frame's age when the fuser published it:
// its delay plus the fusion time), fuser.fuse_latency_ms (p50 / p99 of one fusion, ms),
// error_model.active (the model error-predict serves; null: none heard of yet).
let healthFields = {};
function showHealth(h) {
  const ms = (v) => (Number.isFinite(v) ? `${v.toFixed(1)} ms` : '–');
  const fuse = (h.fuser && h.fuser.fuse_latency_ms) || {};
  healthFields = {
    'latency': ms(h.frame && h.frame.output_age_ms),
    'fuse p50 / p99': `${ms(fuse.p50)} / ${ms(fuse.p99)}`,
  };
  const em = h.error_model || {};
  const m = em.active || (em.status && em.status.serving);
  document.getElementById('model').textContent = m
    ? `${m.name} ${m.version} (${m.kind})` : 'none heard of (is error-predict running?)';
}

function showRegistration(reg) {
  const entries = Array.isArray(reg) ? reg : (reg.sensors || []);
  drawSensors(entries);
  const n = entries.filter((s) => s.status === 'registered').length;
  document.getElementById('registration-summary').textContent =
    `${n} of ${entries.length} registered` + (reg.main_sensor ? `, main ${reg.main_sensor}` : '')
    + (reg.user_mode ? `, ${reg.user_mode} mode` : '') + (reg.frozen ? ', frozen' : '');
  document.querySelector('#sensors tbody').replaceChildren(...entries.map((s) => {
    const tr = document.createElement('tr');
    for (const [text, cls] of [[s.sensor_id ?? s.id, ''], [s.status, `s-${s.status}`],
      [s.rms_cm == null ? '–' : `${s.rms_cm.toFixed(1)} cm`, '']]) {
      const td = document.createElement('td'); td.textContent = text; td.className = cls;
      tr.appendChild(td);
    }
    return tr;
  }));
}

// Captures (GET /api/v1/captures: {"recording": name | null, "captures": [manifest]}): start
// with an optional name, stop the recording one; the newest MAX_CAPTURES_SHOWN are listed.
const MAX_CAPTURES_SHOWN = 8;
const captureError = document.getElementById('capture-error');
function showCaptures(list) {
  if (captureError.dataset.fromPoll) {
    captureError.textContent = '';
    delete captureError.dataset.fromPoll;
  }
  const items = (list.captures || []).slice()
    .sort((a, b) => (b.started_unix_s ?? 0) - (a.started_unix_s ?? 0))
    .slice(0, MAX_CAPTURES_SHOWN);
  document.getElementById('captures').replaceChildren(...items.map((c) => {
    const li = document.createElement('li');
    const recording = c.name === list.recording;
    li.textContent = `${c.name} ${recording ? 'recording' : (c.state ?? '')}`
      + (Number.isFinite(c.duration_s) ? ` ${c.duration_s.toFixed(1)} s` : '');
    if (recording) {
      const stop = document.createElement('button');
      stop.textContent = 'stop';
      stop.addEventListener('click', () => captureCall(
        `api/v1/captures/${encodeURIComponent(c.name)}/stop`, null));
      li.append(' ', stop);
    }
    return li;
  }));
}

async function captureCall(path, body) {
  captureError.textContent = '';
  delete captureError.dataset.fromPoll;
  try {
    await getJson(path, { method: 'POST', headers: { 'Content-Type': 'application/json' },
      body: body === null ? '' : JSON.stringify(body) });
    showCaptures(await getJson('api/v1/captures'));
  } catch (e) {
    captureError.textContent = `capture: ${e.message}`;
  }
}
document.getElementById('capture-form').addEventListener('submit', (ev) => {
  ev.preventDefault();
  const name = document.getElementById('capture-name').value.trim();
  captureCall('api/v1/captures', name ? { name } : null);
});

connect();
poll('api/v1/health', POLL_MS.health, showHealth);
poll('api/v1/registration', POLL_MS.registration, showRegistration, (why) => {
  document.getElementById('registration-summary').textContent = why;
});
poll('api/v1/captures', POLL_MS.captures, showCaptures, (why) => {
  captureError.textContent = why; // e.g. captures off (--no-captures)
  captureError.dataset.fromPoll = '1';
});
animate();
