// ralpmr viewer: a case's planning scene or a capture's scene, MR planes, nerve-sparing distances,
// manual alignment (gizmo / WebXR controllers) saved through the API as `ralpmr nudge` records it.
//
// Frames: the capture scene's `camera` node maps the OpenCV left camera (mm) to glTF metres; its
// child `preop` carries T_mri_to_camera and holds the structures in patient LPS mm.  The MR planes
// and the measurements are added under `preop` in LPS mm, so they move with the alignment.
// The render loop allocates nothing: every vector and matrix it uses is made once here.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { TransformControls } from 'three/addons/controls/TransformControls.js';
import { ScreenLabels } from './labels.js';

const BASE = document.body.dataset.base || '';
const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
// `?without=gizmo,labels,lines,mri,panel`: leave pieces out (benchmarks/viewer.py measures what each costs).
const WITHOUT = new Set((params.get('without') || '').split(',').filter(Boolean));

const api = {
  /** Fetch JSON; *timing*, if given, gets the server's `Server-Timing` durations (ms) by name. */
  async json(path, init, timing) {
    const r = await fetch(BASE + path, init);
    const body = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(body.error || `${r.status} ${r.statusText}`);
    if (timing) {
      for (const m of (r.headers.get('Server-Timing') || '').matchAll(/([\w-]+);dur=([\d.]+)/g)) timing[m[1]] = parseFloat(m[2]);
    }
    return body;
  },
};

function setStatus(text, kind = '') {
  const s = $('status');
  s.textContent = text;
  s.className = kind;
}

function esc(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));
}

// ------------------------------------------------------------------------------------------ routing

const route = (() => {
  const path = location.pathname.slice(BASE.length);
  let m = path.match(/^\/cases\/([^/]+)\/captures\/([^/]+)\/?$/);
  if (m) return { kind: 'capture', caseId: decodeURIComponent(m[1]), captureId: decodeURIComponent(m[2]) };
  m = path.match(/^\/cases\/([^/]+)\/?$/);
  if (m) return { kind: 'case', caseId: decodeURIComponent(m[1]) };
  return { kind: 'index' };
})();

function caseUrl(c) { return `${BASE}/cases/${encodeURIComponent(c)}`; }
function captureUrl(c, k) { return `${caseUrl(c)}/captures/${encodeURIComponent(k)}`; }

async function showIndex() {
  $('index').hidden = false;
  const cases = await api.json('/api/cases');
  const ul = $('case-list');
  if (!cases.length) ul.innerHTML = '<li>No cases yet: run <code>ralpmr demo</code> or <code>ralpmr preop CASE</code>.</li>';
  for (const c of cases) {
    const li = document.createElement('li');
    const caps = c.captures.map((k) => `<li><a class="capture-link" href="${captureUrl(c.id, k)}">${esc(k)}</a></li>`).join('');
    li.innerHTML = `<a class="case-link" href="${caseUrl(c.id)}"><b>${esc(c.display_name)}</b></a>` +
      ` <span class="hint">${esc(c.id)} · ${c.has_preop ? 'pre-op models' : 'no pre-op yet'} · ${c.captures.length} capture(s)</span>` +
      (caps ? `<ul>${caps}</ul>` : '');
    ul.appendChild(li);
  }
  setStatus(`${cases.length} case(s)`);
  window.ralpmrViewer = { ready: true, route };
}

// ------------------------------------------------------------------------------------------ viewer

const V = {
  route, ready: false, errors: [], frames: 0,
  renderer: null, scene: null, world: null, camera: null, endoCam: null, orbit: null, gizmo: null, tool: null,
  gltf: null, preop: null, pivot: null, pivotStart: new THREE.Matrix4(), structures: [],
  endoscope: null, endoscopeMode: false, endoViewport: null,
  mri: null, measurements: [], lastSaveMs: null, registration: null, dirty: false, locked: false,
  xr: { session: null, device: null },
};
window.ralpmrViewer = V;

// Scratch objects for the render loop (never allocate per frame).
const _v1 = new THREE.Vector3();
const _v2 = new THREE.Vector3();
const _v3 = new THREE.Vector3();
const _m1 = new THREE.Matrix4();
const _box = new THREE.Box3();

function rowsOf(m) {
  const e = m.elements; // column-major
  return [[e[0], e[4], e[8], e[12]], [e[1], e[5], e[9], e[13]], [e[2], e[6], e[10], e[14]], [e[3], e[7], e[11], e[15]]];
}
function matrixFromRows(r) {
  return new THREE.Matrix4().set(...r[0], ...r[1], ...r[2], ...r[3]);
}

function initRenderer() {
  const canvas = $('view');
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, powerPreference: 'high-performance' });
  renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
  renderer.setClearColor(0x05080b);
  renderer.xr.enabled = true;
  V.renderer = renderer;
  V.labels = new ScreenLabels($('labels'));
  V.scene = new THREE.Scene();
  V.world = new THREE.Group();
  V.world.name = 'world';
  V.scene.add(V.world);
  V.camera = new THREE.PerspectiveCamera(40, 1, 0.001, 20);
  V.endoCam = new THREE.PerspectiveCamera(40, 1, 0.001, 2);
  V.endoCam.matrixAutoUpdate = false;
  V.scene.add(V.camera);
  V.scene.add(new THREE.HemisphereLight(0xffffff, 0x303840, 1.6));
  // One head light, moved to whichever camera is active: the surgeon's view is always lit from the
  // eye, and a second directional light would cost every fragment of every frame (benchmarks/viewer.py).
  V.headLight = new THREE.DirectionalLight(0xffffff, 1.8);
  attachHeadLight(V.camera);
  V.scene.add(V.endoCam);
  V.orbit = new OrbitControls(V.camera, canvas);
  V.orbit.enableDamping = false;
  window.addEventListener('resize', resize);
  resize();
}

function attachHeadLight(camera) {
  camera.add(V.headLight);
  if (camera === V.endoCam) V.headLight.position.set(0, 0, 1);
  else V.headLight.position.set(0.2, 0.4, 1);
}

function resize() {
  if (V.labels) V.labels.markStale();
  const stage = $('stage');
  const w = stage.clientWidth, h = stage.clientHeight;
  if (!w || !h) return;
  if (V.endoscopeMode) { updateEndoscopeViewport(); return; }
  const c = V.renderer.domElement;
  c.style.width = '100%'; c.style.height = '100%'; c.style.marginLeft = '0'; c.style.marginTop = '0';
  V.renderer.setSize(w, h, false);
  V.camera.aspect = w / h;
  V.camera.updateProjectionMatrix();
}

// ------------------------------------------------------------------------------------------ scene

async function loadScene(url) {
  const loader = new GLTFLoader();
  const gltf = await loader.loadAsync(url);
  V.gltf = gltf;
  V.world.add(gltf.scene);
  V.preop = gltf.scene.getObjectByName('preop');
  V.endoscope = gltf.scene.getObjectByName('endoscope') || null;
  if (V.endoscope && !V.endoscope.isCamera) V.endoscope = V.endoscope.children.find((c) => c.isCamera) || V.endoscope;
  gltf.scene.updateMatrixWorld(true);
  insertPivot();
  buildStructureList(gltf.scene);
}

function prostateCentreLocal(target) {
  const prostate = V.preop.getObjectByName('prostate') || V.preop;
  _box.setFromObject(prostate, true);
  // Box in world; take its centre into preop-local (LPS mm).
  _box.getCenter(target);
  return V.preop.worldToLocal(target);
}

function insertPivot() {
  // The gizmo and the controllers turn the models about the prostate centre (as `ralpmr nudge` does),
  // so a pivot at that centre sits between `preop` and its parent.
  const preop = V.preop, parent = preop.parent;
  const cLocal = prostateCentreLocal(new THREE.Vector3());
  const c = cLocal.clone().applyMatrix4(preop.matrix); // in the parent's frame (camera mm for captures)
  const pivot = new THREE.Group();
  pivot.name = 'alignment_pivot';
  pivot.position.copy(c);
  parent.add(pivot);
  pivot.updateMatrix();
  preop.matrix.premultiply(_m1.makeTranslation(-c.x, -c.y, -c.z));
  preop.matrix.decompose(preop.position, preop.quaternion, preop.scale);
  pivot.add(preop);
  V.pivot = pivot;
  V.pivotStart.copy(pivot.matrix);
  V.prostateCentreLps = cLocal;
}

/** The pre-op transform now (preop frame → its parent, i.e. T_mri_to_camera for captures), row-major. */
function currentTransform() {
  V.pivot.updateMatrix();
  V.preop.updateMatrix();
  return rowsOf(_m1.multiplyMatrices(V.pivot.matrix, V.preop.matrix));
}
/** The correction since the last save: T_correction = P · P0⁻¹ in the parent (camera mm) frame. */
function correction() {
  V.pivot.updateMatrix();
  return rowsOf(new THREE.Matrix4().copy(V.pivotStart).invert().premultiply(V.pivot.matrix));
}
function setPivotMatrix(m) {
  m.decompose(V.pivot.position, V.pivot.quaternion, V.pivot.scale);
  V.pivot.updateMatrix();
}

function organColor(obj) {
  const m = obj.material;
  return m && m.color ? '#' + m.color.getHexString() : '#888';
}

function buildStructureList(root) {
  const tbody = $('structures').querySelector('tbody');
  tbody.innerHTML = '';
  const items = [];
  const preopNodes = V.preop ? V.preop.children.filter((o) => o.name && (o.isMesh || o.isLine || o.isLineSegments)) : [];
  for (const o of preopNodes) items.push(o);
  const surface = root.getObjectByName('stereo_surface');
  if (surface) items.push(surface);
  V.structures = items;
  for (const o of items) {
    const label = (o.userData && o.userData.display_name) || (o.name === 'stereo_surface' ? 'Stereo surface' : o.name);
    const tr = document.createElement('tr');
    tr.dataset.node = o.name;
    const opacity = o.material ? o.material.opacity : 1;
    tr.innerHTML = `<td><input type="checkbox" checked aria-label="show ${esc(label)}"></td>` +
      `<td class="name"><span class="swatch" style="background:${organColor(o)}"></span>${esc(label)}</td>` +
      `<td><input type="range" min="0" max="1" step="0.05" value="${opacity}" aria-label="opacity of ${esc(label)}"></td>`;
    const [vis, op] = tr.querySelectorAll('input');
    vis.addEventListener('change', () => { o.visible = vis.checked; });
    op.addEventListener('input', () => setOpacity(o, parseFloat(op.value)));
    tbody.appendChild(tr);
  }
}

function setOpacity(o, a) {
  const m = o.material;
  if (!m) return;
  m.opacity = a;
  const t = a < 0.999;
  if (m.transparent !== t) { m.transparent = t; m.needsUpdate = true; }
  m.depthWrite = !t;
}

// ------------------------------------------------------------------------------------------ cameras

function frameAll() {
  leaveEndoscopeView();
  V.world.updateMatrixWorld(true);
  _box.setFromObject(V.preop, true);
  const c = _box.getCenter(new THREE.Vector3());
  const r = _box.getSize(new THREE.Vector3()).length() * 0.5 || 0.05;
  const d = r / Math.sin(THREE.MathUtils.degToRad(V.camera.fov) / 2) * 1.1;
  // Capture scenes: start behind the endoscope, slightly above; planning scenes: facing the patient (+Z anterior).
  const dir = V.endoscope ? new THREE.Vector3(0.25, 0.35, 1).normalize() : new THREE.Vector3(0.15, 0.25, 1).normalize();
  V.camera.position.copy(c).addScaledVector(dir, d);
  V.orbit.target.copy(c);
  V.camera.near = d / 100;
  V.camera.far = d * 100;
  V.camera.updateProjectionMatrix();
  V.orbit.update();
}

function endoscopeProjection(K, w, h, near, far, target) {
  const [fx, fy, cx, cy] = [K[0][0], K[1][1], K[0][2], K[1][2]];
  // OpenCV intrinsics as an off-centre GL frustum (the glTF camera itself can only be centred).
  return target.set(
    2 * fx / w, 0, 1 - 2 * cx / w, 0,
    0, 2 * fy / h, 2 * cy / h - 1, 0,
    0, 0, -(far + near) / (far - near), -2 * far * near / (far - near),
    0, 0, -1, 0);
}

function enterEndoscopeView() {
  if (!V.endoscope) return;
  V.endoscopeMode = true;
  V.world.updateMatrixWorld(true);
  V.endoCam.matrix.copy(V.endoscope.matrixWorld);
  V.endoCam.matrixWorld.copy(V.endoscope.matrixWorld);
  V.endoCam.matrixWorldInverse.copy(V.endoscope.matrixWorld).invert();
  const ex = V.endoscope.userData || {};
  const size = ex.image_size || [1280, 1024];
  const K = ex.K || [[V.endoscope.aspect, 0, 0], [0, 1, 0], [0, 0, 1]];
  endoscopeProjection(K, size[0], size[1], 0.002, 2.0, V.endoCam.projectionMatrix);
  V.endoCam.projectionMatrixInverse.copy(V.endoCam.projectionMatrix).invert();
  V.endoImageSize = size;
  updateEndoscopeViewport();
  if (V.gizmo) V.gizmo.camera = V.endoCam;
  attachHeadLight(V.endoCam);
  V.orbit.enabled = false; // the endoscope does not orbit: Overview leaves this view
  $('btn-endoscope').classList.add('on');
}

function updateEndoscopeViewport() {
  // The canvas itself takes the image's aspect (centred in the stage), so the gizmo, the ruler and
  // screenshots all see the same rectangle as overlay.png.
  const stage = $('stage'), canvas = V.renderer.domElement;
  const W = stage.clientWidth, H = stage.clientHeight;
  const a = V.endoImageSize[0] / V.endoImageSize[1];
  let w = W, h = W / a;
  if (h > H) { h = H; w = H * a; }
  w = Math.round(w); h = Math.round(h);
  canvas.style.width = `${w}px`; canvas.style.height = `${h}px`;
  canvas.style.marginLeft = `${Math.round((W - w) / 2)}px`; canvas.style.marginTop = `${Math.round((H - h) / 2)}px`;
  V.renderer.setSize(w, h, false);
  V.endoViewport = { w, h };
  V.labels.markStale();
}

function leaveEndoscopeView() {
  if (!V.endoscopeMode) return;
  V.endoscopeMode = false;
  // Continue orbiting from where the endoscope looked.
  V.endoCam.matrixWorld.decompose(V.camera.position, V.camera.quaternion, _v1);
  V.orbit.target.copy(V.preop.localToWorld(_v2.copy(V.prostateCentreLps)));
  V.camera.updateMatrixWorld();
  if (V.gizmo) V.gizmo.camera = V.camera;
  attachHeadLight(V.camera);
  V.orbit.enabled = true;
  resize();
  $('btn-endoscope').classList.remove('on');
}

// ------------------------------------------------------------------------------------------ MR planes

const ORIENT = {
  // u, v: the plane's in-plane axes (patient LPS), n = u × v; `axis`: the volume axis the slider moves along.
  axial: { u: [1, 0, 0], v: [0, 1, 0], axis: 2 },
  sagittal: { u: [0, 1, 0], v: [0, 0, 1], axis: 0 },
  coronal: { u: [1, 0, 0], v: [0, 0, 1], axis: 1 },
};

async function loadMri(caseId, geo, tumourLps) {
  const r = await fetch(`${BASE}/api/cases/${encodeURIComponent(caseId)}/preop/${geo.file}`);
  if (!r.ok) throw new Error(`MR volume: ${r.status}`);
  const vol = new Uint8Array(await r.arrayBuffer());
  const [nx, ny, nz] = geo.size_xyz, s = geo.spacing_mm, o = geo.origin_lps_mm;
  if (vol.length !== nx * ny * nz) throw new Error('MR volume size does not match its geometry');
  const n = [nx, ny, nz];
  const centre = tumourLps || (V.prostateCentreLps ? V.prostateCentreLps.toArray() : [o[0] + s * nx / 2, o[1] + s * ny / 2, o[2] + s * nz / 2]);
  const planes = {};
  for (const [name, def] of Object.entries(ORIENT)) {
    const iu = def.u.indexOf(1), iv = def.v.indexOf(1);
    const w = n[iu], h = n[iv];
    const data = new Uint8Array(w * h * 4);
    const tex = new THREE.DataTexture(data, w, h, THREE.RGBAFormat);
    tex.colorSpace = THREE.SRGBColorSpace;
    tex.magFilter = THREE.LinearFilter;
    tex.minFilter = THREE.LinearFilter;
    const mat = new THREE.MeshBasicMaterial({ map: tex, side: THREE.DoubleSide, transparent: true, opacity: 0.85, depthWrite: false });
    const mesh = new THREE.Mesh(new THREE.PlaneGeometry(w * s, h * s), mat);
    mesh.name = `mri_${name}`;
    const u = new THREE.Vector3(...def.u), v = new THREE.Vector3(...def.v), nn = new THREE.Vector3().crossVectors(u, v);
    mesh.quaternion.setFromRotationMatrix(new THREE.Matrix4().makeBasis(u, v, nn));
    mesh.visible = false;
    mesh.renderOrder = 2;
    V.preop.add(mesh);
    const index = Math.min(n[def.axis] - 1, Math.max(0, Math.round((centre[def.axis] - o[def.axis]) / s)));
    planes[name] = { def, mesh, tex, data, w, h, iu, iv, index };
  }
  V.mri = { geo, vol, n, planes, active: 'axial' };
  for (const name of Object.keys(planes)) setSlice(name, planes[name].index);
  $('sec-mri').hidden = false;
  $('mri-orientation').addEventListener('change', (e) => activatePlane(e.target.value));
  $('mri-slice').addEventListener('input', (e) => setSlice(V.mri.active, parseInt(e.target.value, 10)));
  $('mri-show').addEventListener('change', () => activatePlane(V.mri.active));
  $('mri-opacity').addEventListener('input', (e) => {
    for (const p of Object.values(V.mri.planes)) p.mesh.material.opacity = parseFloat(e.target.value);
  });
  activatePlane('axial');
}

function activatePlane(name) {
  const m = V.mri;
  m.active = name;
  for (const [k, p] of Object.entries(m.planes)) p.mesh.visible = k === name && $('mri-show').checked;
  const p = m.planes[name];
  const slider = $('mri-slice');
  slider.max = String(m.n[p.def.axis] - 1);
  slider.value = String(p.index);
  showSlicePosition(p);
}

function showSlicePosition(p) {
  const g = V.mri.geo;
  const mm = g.origin_lps_mm[p.def.axis] + g.spacing_mm * p.index;
  const label = ['L', 'P', 'S'][p.def.axis];
  $('mri-pos').textContent = `${label} ${mm.toFixed(1)} mm`;
}

/** Fill plane *name*'s texture with slice *index* (on input only: not per frame). */
function setSlice(name, index) {
  const m = V.mri, p = m.planes[name];
  const [nx, ny, nz] = m.n, s = m.geo.spacing_mm, o = m.geo.origin_lps_mm;
  index = Math.min(m.n[p.def.axis] - 1, Math.max(0, index | 0));
  p.index = index;
  const vol = m.vol, data = p.data, w = p.w, h = p.h;
  const sx = 1, sy = nx, sz = nx * ny;
  const strides = [sx, sy, sz];
  const su = strides[p.iu], sv = strides[p.iv], base = index * strides[p.def.axis];
  for (let j = 0; j < h; j++) {
    let src = base + j * sv, dst = j * w * 4;
    for (let i = 0; i < w; i++, src += su, dst += 4) {
      const g = vol[src];
      data[dst] = g; data[dst + 1] = g; data[dst + 2] = g; data[dst + 3] = g > 0 ? 255 : 0;
    }
  }
  p.tex.needsUpdate = true;
  const c = [o[0] + s * (nx - 1) / 2, o[1] + s * (ny - 1) / 2, o[2] + s * (nz - 1) / 2];
  c[p.def.axis] = o[p.def.axis] + s * index;
  p.mesh.position.set(c[0], c[1], c[2]);
  if (name === m.active) {
    $('mri-slice').value = String(index);
    showSlicePosition(p);
  }
}

// ------------------------------------------------------------------------------------------ measurements

function textSprite(text, color = '#ffd54a') {
  const canvas = document.createElement('canvas');
  const ctx = canvas.getContext('2d');
  const font = '600 44px system-ui, sans-serif';
  ctx.font = font;
  const w = Math.ceil(ctx.measureText(text).width) + 28;
  canvas.width = w; canvas.height = 64;
  ctx.font = font;
  ctx.fillStyle = 'rgba(10,14,18,0.78)';
  ctx.fillRect(0, 0, w, 64);
  ctx.fillStyle = color;
  ctx.textBaseline = 'middle';
  ctx.fillText(text, 14, 34);
  const tex = new THREE.CanvasTexture(canvas);
  tex.colorSpace = THREE.SRGBColorSpace;
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: tex, depthTest: false, sizeAttenuation: false }));
  sprite.renderOrder = 10;
  sprite.userData.aspect = w / 64;
  return sprite;
}

function localLabelScale(obj, sprite, screenFraction = 0.035) {
  // Sprites without size attenuation are sized in their parents' units; undo the scene's scale.
  V.scene.updateMatrixWorld(true);
  const k = _v1.setFromMatrixColumn(obj.matrixWorld, 0).length();
  sprite.scale.set(screenFraction * sprite.userData.aspect / k, screenFraction / k, 1);
}

function drawMeasurement(a, b, text, color, stack = 0) {
  const group = new THREE.Group();
  if (!WITHOUT.has('lines')) {
    const g = new THREE.BufferGeometry().setFromPoints([a, b]);
    const line = new THREE.Line(g, new THREE.LineBasicMaterial({ color, depthTest: false, transparent: true }));
    line.renderOrder = 9;
    group.add(line);
  }
  V.preop.add(group);
  if (!WITHOUT.has('labels')) {
    // On the screen a DOM label (no draw call); in a headset, where the DOM is not seen, a sprite.
    const css = '#' + new THREE.Color(color).getHexString();
    const label = textSprite(text, css);
    label.position.copy(a).add(b).multiplyScalar(0.5);
    label.center.set(0.5, 0.5 - 1.15 * stack);
    label.visible = V.xr.session !== null;
    group.add(label);
    localLabelScale(V.preop, label);
    group.userData.label = label;
    V.labels.add(group, label.position, text, css, stack);
  }
  return group;
}

function showMeasurements(list) {
  const tbody = $('measurements').querySelector('tbody');
  tbody.innerHTML = '';
  if (!list || !list.length) {
    tbody.innerHTML = '<tr><td class="hint">No tumour modelled: no distances.</td></tr>';
    return;
  }
  for (const m of list) {
    const a = new THREE.Vector3(...m.from_point_mri), b = new THREE.Vector3(...m.to_point_mri);
    const color = m.kind === 'capsule' ? 0xffd54a : 0x7fd4ff;
    // Stack the labels on screen: the distances of one tumour start close together.
    const group = drawMeasurement(a, b, `${m.distance_mm.toFixed(1)} mm`, color, V.measurements.length);
    group.name = `measure:${m.name}`;
    const tr = document.createElement('tr');
    tr.dataset.measure = m.name;
    tr.innerHTML = `<td><input type="checkbox" checked aria-label="show ${esc(m.name)}"></td><td>${esc(m.name)}</td>` +
      `<td class="num${m.distance_mm < 2 ? ' close' : ''}">${m.distance_mm.toFixed(1)} mm</td>`;
    tr.querySelector('input').addEventListener('change', (e) => { group.visible = e.target.checked; });
    tbody.appendChild(tr);
    V.measurements.push({ ...m, group });
  }
}

// Point-to-point measurement (mouse clicks on the models, or the controller trigger in VR).
const ruler = { active: false, points: [], group: null, distance: null };

function rulerAdd(pointWorld) {
  const p = V.preop.worldToLocal(pointWorld.clone()); // LPS mm
  if (ruler.points.length >= 2) rulerClear();
  ruler.points.push(p);
  if (ruler.points.length === 2) {
    const [a, b] = ruler.points;
    ruler.distance = a.distanceTo(b);
    ruler.group = drawMeasurement(a, b, `${ruler.distance.toFixed(1)} mm`, 0x9cff7a);
    $('measure-out').textContent = `${ruler.distance.toFixed(1)} mm`;
    setStatus(`measured ${ruler.distance.toFixed(1)} mm`);
    hud(`${ruler.distance.toFixed(1)} mm`);
  } else {
    $('measure-out').textContent = 'first point placed';
  }
}
function rulerClear() {
  if (ruler.group) { ruler.group.removeFromParent(); V.labels.remove(ruler.group); }
  ruler.group = null; ruler.points = []; ruler.distance = null;
}
V.ruler = ruler;

const raycaster = new THREE.Raycaster();
const _ndc = new THREE.Vector2();
function pickables() {
  const out = V.structures.filter((o) => o.visible && o.isMesh);
  if (V.mri) { const p = V.mri.planes[V.mri.active]; if (p.mesh.visible) out.push(p.mesh); }
  return out;
}

function onCanvasClick(ev) {
  if (!ruler.active) return;
  const rect = V.renderer.domElement.getBoundingClientRect();
  _ndc.set(((ev.clientX - rect.left) / rect.width) * 2 - 1, -((ev.clientY - rect.top) / rect.height) * 2 + 1);
  raycaster.setFromCamera(_ndc, V.endoscopeMode ? V.endoCam : V.camera);
  const hit = raycaster.intersectObjects(pickables(), false)[0];
  if (hit) rulerAdd(hit.point);
}

// ------------------------------------------------------------------------------------------ alignment

function markDirty() {
  V.dirty = true;
  $('btn-save').disabled = false;
  $('btn-discard').disabled = false;
}

function initGizmo() {
  // The gizmo exists from the start but is attached (and its helper in the scene) only while Move or
  // Rotate is chosen: an unused gizmo's ~20 visible handles are transparent draw calls every frame.
  const gizmo = new TransformControls(V.camera, V.renderer.domElement);
  gizmo.setSize(0.6);
  gizmo.addEventListener('dragging-changed', (e) => { V.orbit.enabled = !e.value && !V.endoscopeMode; });
  gizmo.addEventListener('objectChange', markDirty);
  V.gizmo = gizmo;
  updateGizmoOnChange(gizmo);
  $('btn-move').onclick = () => setTool(V.tool === 'translate' ? null : 'translate');
  $('btn-rotate').onclick = () => setTool(V.tool === 'rotate' ? null : 'rotate');
  $('lock').addEventListener('change', (e) => setLocked(e.target.checked));
  $('btn-save').onclick = () => saveAlignment();
  $('btn-discard').onclick = () => { setPivotMatrix(V.pivotStart.clone()); V.dirty = false; $('btn-save').disabled = true; $('btn-discard').disabled = true; };
  window.addEventListener('keydown', onToolKey);
  showGizmo();
}

/** The alignment tool: 'translate' (Move), 'rotate' (Rotate) or null (view only: orbit, no gizmo). */
function setTool(tool) {
  V.tool = tool;
  if (tool && V.gizmo) V.gizmo.setMode(tool);
  $('btn-move').classList.toggle('on', tool === 'translate');
  $('btn-rotate').classList.toggle('on', tool === 'rotate');
  showGizmo();
}

/** Keyboard: W move, E rotate, Esc view only (three.js's editor keys); not while typing in a field. */
function onToolKey(ev) {
  const tag = ev.target && ev.target.tagName;
  if (tag === 'INPUT' || tag === 'SELECT' || tag === 'TEXTAREA' || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  const tool = { w: 'translate', e: 'rotate', Escape: null }[ev.key];
  if (tool !== undefined) setTool(tool);
}

/** Attach the gizmo and put its helper in the scene only while a tool is chosen, unlocked, outside VR. */
function showGizmo() {
  const gizmo = V.gizmo;
  if (!gizmo) return;
  const helper = gizmo.getHelper();
  if (V.tool && !V.locked && !V.xr.session) {
    if (gizmo.object !== V.pivot) gizmo.attach(V.pivot);
    if (helper.parent !== V.scene) V.scene.add(helper);
  } else {
    if (gizmo.dragging) gizmo.pointerUp({ button: 0 });
    if (gizmo.object) gizmo.detach();
    helper.removeFromParent();
  }
}

/**
 * TransformControls re-poses its ~60 handles on every frame, allocating as it goes (arrays, a
 * quaternion), although nothing about them changes unless the camera, the attached object or one of
 * the control's properties does (every property change fires 'change'): re-pose only then.
 */
function updateGizmoOnChange(gizmo) {
  const root = gizmo.getHelper();
  const full = root.updateMatrixWorld;
  const seen = { stale: true, camera: null, cameraWorld: new THREE.Matrix4(), projection: new THREE.Matrix4(), object: new THREE.Matrix4() };
  gizmo.addEventListener('change', () => { seen.stale = true; });
  root.updateMatrixWorld = function updateIfChanged(force) {
    const cam = gizmo.camera, obj = gizmo.object;
    if (!force && !seen.stale && cam === seen.camera && cam.matrixWorld.equals(seen.cameraWorld) &&
        cam.projectionMatrix.equals(seen.projection) && (!obj || obj.matrixWorld.equals(seen.object))) return;
    full.call(this, force);
    seen.stale = false;
    seen.camera = cam;
    seen.cameraWorld.copy(cam.matrixWorld);
    seen.projection.copy(cam.projectionMatrix);
    if (obj) seen.object.copy(obj.matrixWorld);
  };
}

function setLocked(on) {
  V.locked = on;
  $('lock').checked = on;
  if (V.gizmo) V.gizmo.enabled = !on;
  showGizmo();
  hud(on ? 'models locked' : 'models unlocked');
}

async function saveAlignment() {
  if (!V.registration) return null;
  const t0 = performance.now();
  const body = { T_correction: correction() };
  setStatus('saving…');
  $('btn-save').disabled = true;
  // Where a save's time goes: the capture API (server), the round trip, the re-rendered overlay on screen.
  const timing = {};
  V.lastSave = { timing, savedMs: null, overlayMs: null };
  try {
    const { registration } = await api.json(
      `/api/cases/${encodeURIComponent(route.caseId)}/captures/${encodeURIComponent(route.captureId)}/alignment`,
      { method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(body) }, timing);
    V.lastSaveMs = V.lastSave.savedMs = performance.now() - t0;
    afterChange(registration, t0);
    setStatus(`alignment saved (entry ${registration.history.length - 1}) in ${V.lastSaveMs.toFixed(0)} ms`, 'ok');
    hud('alignment saved');
    return registration;
  } catch (e) {
    setStatus(`save failed: ${e.message}`, 'bad');
    hud('save failed');
    $('btn-save').disabled = false;
    throw e;
  }
}

async function revertTo(entry) {
  const { registration } = await api.json(
    `/api/cases/${encodeURIComponent(route.caseId)}/captures/${encodeURIComponent(route.captureId)}/revert`,
    { method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ to_entry: entry }) });
  afterChange(registration);
  setStatus(`restored entry ${entry} (new entry ${registration.history.length - 1})`, 'ok');
  return registration;
}

function afterChange(reg, t0 = null) {
  V.registration = reg;
  // Place the models where the server now says they are, and make that the new start.
  V.preop.updateMatrix();
  const T = matrixFromRows(reg.T_mri_to_camera);
  setPivotMatrix(T.multiply(_m1.copy(V.preop.matrix).invert()));
  V.pivotStart.copy(V.pivot.matrix);
  V.dirty = false;
  $('btn-discard').disabled = true;
  $('btn-save').disabled = true;
  showInfo(reg);
  showHistory(reg);
  const img = $('overlay-img');
  if (!img.hidden) {
    if (t0 !== null) img.onload = () => { V.lastSave.overlayMs = performance.now() - t0; img.onload = null; };
    img.src = `${img.dataset.src}?v=${Date.now()}`;
  }
}

function showHistory(reg) {
  const ol = $('history');
  ol.innerHTML = '';
  const h = reg.history || [];
  if (!h.length) { ol.innerHTML = '<li class="hint">automatic registration, not corrected</li>'; return; }
  h.forEach((e, i) => {
    const li = document.createElement('li');
    li.className = i === h.length - 1 ? 'current' : '';
    const who = [e.user, e.source].filter(Boolean).join(' · ');
    li.innerHTML = `${esc(e.action || 'change')} ${esc((e.time_utc || '').replace('T', ' ').replace('+00:00', 'Z'))}` +
      (who ? ` <span class="hint">${esc(who)}</span>` : '');
    if (i < h.length - 1) {
      const b = document.createElement('button');
      b.textContent = 'undo to here';
      b.onclick = () => revertTo(i).catch((err) => setStatus(`undo failed: ${err.message}`, 'bad'));
      li.appendChild(b);
    }
    ol.appendChild(li);
  });
}

function showInfo(reg) {
  const dl = $('info');
  const st = reg.status || 'unknown';
  const rows = [
    ['status', `<span class="status-${esc(st)}">${esc(st)}</span>${reg.reason ? ' · ' + esc(reg.reason) : ''}`],
    ['residual', reg.mean_residual_mm != null ? `${Number(reg.mean_residual_mm).toFixed(2)} mm mean` : '–'],
    ['inliers', reg.inlier_fraction != null ? `${(100 * reg.inlier_fraction).toFixed(0)} %` : '–'],
    ['corrections', String((reg.history || []).length)],
  ];
  dl.innerHTML = rows.map(([k, v]) => `<dt>${k}</dt><dd>${v}</dd>`).join('');
}

// ------------------------------------------------------------------------------------------ WebXR

const xrState = {
  controllers: [], squeezing: [false, false], grabbedBy: -1, planeDrag: null, scale: null,
  buttons: [[false, false], [false, false]], worldBefore: new THREE.Matrix4(), hud: null,
};

function hud(text) {
  if (!xrState.hud) return;
  const old = xrState.hud;
  const s = textSprite(text, '#e6f2ff');
  s.material.sizeAttenuation = true;
  s.scale.set(0.03 * s.userData.aspect, 0.03, 1);
  s.position.set(0, 0.06, -0.05);
  old.parent.add(s);
  old.removeFromParent();
  old.material.map.dispose();
  old.material.dispose();
  xrState.hud = s;
}

function initXR() {
  const r = V.renderer;
  for (let i = 0; i < 2; i++) {
    const c = r.xr.getController(i);
    c.userData.index = i;
    const ray = new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(), new THREE.Vector3(0, 0, -1)]),
      new THREE.LineBasicMaterial({ color: 0x3fa7d6 }));
    ray.scale.z = 0.3;
    c.add(ray);
    c.add(new THREE.Mesh(new THREE.SphereGeometry(0.006, 12, 8), new THREE.MeshBasicMaterial({ color: 0x3fa7d6 })));
    c.addEventListener('squeezestart', () => onSqueezeStart(i));
    c.addEventListener('squeezeend', () => onSqueezeEnd(i));
    c.addEventListener('selectstart', () => onSelect(i));
    V.scene.add(c);
    xrState.controllers.push(c);
  }
  const s = textSprite('ralpmr', '#e6f2ff');
  s.material.sizeAttenuation = true;
  xrState.controllers[0].add(s);
  xrState.hud = s;
  hud('squeeze: grab · both: scale · trigger: measure · A/X: save · B/Y: lock');
  r.xr.addEventListener('sessionstart', onSessionStart);
  r.xr.addEventListener('sessionend', onSessionEnd);
}

function controllerRayHit(i, objects) {
  const c = xrState.controllers[i];
  c.updateMatrixWorld();
  _m1.identity().extractRotation(c.matrixWorld);
  raycaster.ray.origin.setFromMatrixPosition(c.matrixWorld);
  raycaster.ray.direction.set(0, 0, -1).applyMatrix4(_m1);
  return raycaster.intersectObjects(objects, false)[0] || null;
}

function onSqueezeStart(i) {
  xrState.squeezing[i] = true;
  const other = 1 - i;
  if (xrState.squeezing[other]) { startScale(); return; }
  if (V.mri) {
    const plane = V.mri.planes[V.mri.active];
    if (plane.mesh.visible && controllerRayHit(i, [plane.mesh])) { startPlaneDrag(i, plane); return; }
  }
  if (V.locked) { hud('locked: unlock with B/Y'); return; }
  xrState.controllers[i].attach(V.pivot);
  xrState.grabbedBy = i;
}

function releaseGrab() {
  if (xrState.grabbedBy < 0) return;
  V.pivot.parent !== V.preopParent && V.preopParent.attach(V.pivot);
  xrState.grabbedBy = -1;
  V.pivot.updateMatrix();
  markDirty();
}

function onSqueezeEnd(i) {
  xrState.squeezing[i] = false;
  if (xrState.scale) { xrState.scale = null; return; }
  if (xrState.planeDrag && xrState.planeDrag.i === i) { xrState.planeDrag = null; return; }
  if (xrState.grabbedBy === i) releaseGrab();
}

function startScale() {
  releaseGrab(); // both grips scale the whole scene, not the models
  xrState.planeDrag = null;
  const [a, b] = xrState.controllers;
  const d0 = _v1.setFromMatrixPosition(a.matrixWorld).distanceTo(_v2.setFromMatrixPosition(b.matrixWorld));
  const mid0 = _v1.add(_v2).multiplyScalar(0.5).clone();
  xrState.scale = { d0: Math.max(d0, 1e-3), mid0, s0: V.world.scale.x, p0: V.world.position.clone() };
}

function startPlaneDrag(i, plane) {
  const c = xrState.controllers[i];
  const p = V.preop.worldToLocal(_v1.setFromMatrixPosition(c.matrixWorld));
  xrState.planeDrag = { i, plane, start: p.getComponent(plane.def.axis), index0: plane.index };
  hud('MR plane: move through the volume');
}

function onSelect(i) {
  const hit = controllerRayHit(i, pickables());
  if (hit) { rulerAdd(hit.point); return; }
  rulerAdd(_v3.setFromMatrixPosition(xrState.controllers[i].matrixWorld).clone());
}

function pollButtons(session) {
  // A/X (xr-standard index 4) saves, B/Y (5) toggles the lock; edges only.
  const sources = session.inputSources;
  for (let k = 0; k < sources.length; k++) {
    const src = sources[k];
    const gp = src.gamepad;
    if (!gp) continue;
    const i = src.handedness === 'left' ? 0 : 1;
    for (let b = 0; b < 2; b++) {
      const btn = gp.buttons[4 + b];
      const pressed = !!(btn && btn.pressed);
      if (pressed && !xrState.buttons[i][b]) {
        if (b === 0) saveAlignment().catch(() => {});
        else setLocked(!V.locked);
      }
      xrState.buttons[i][b] = pressed;
    }
  }
}

function xrFrame() {
  const s = xrState;
  if (s.scale) {
    const [a, b] = s.controllers;
    _v1.setFromMatrixPosition(a.matrixWorld);
    _v2.setFromMatrixPosition(b.matrixWorld);
    const f = _v1.distanceTo(_v2) / s.scale.d0;
    V.world.scale.setScalar(s.scale.s0 * f);
    // Scale about the point between the hands.
    V.world.position.copy(s.scale.p0).sub(s.scale.mid0).multiplyScalar(f).add(s.scale.mid0);
  } else if (s.planeDrag) {
    const d = s.planeDrag, c = s.controllers[d.i];
    V.preop.worldToLocal(_v1.setFromMatrixPosition(c.matrixWorld));
    const di = Math.round((_v1.getComponent(d.plane.def.axis) - d.start) / V.mri.geo.spacing_mm);
    if (d.index0 + di !== d.plane.index) setSlice(V.mri.active, d.index0 + di);
  }
  pollButtons(V.xr.session);
}

function onSessionStart() {
  V.xr.session = V.renderer.xr.getSession();
  xrState.worldBefore.copy(V.world.matrix);
  // Put the prostate at chest height 45 cm in front, 5x life size (both grips rescale).
  V.world.updateMatrixWorld(true);
  const c = V.preop.localToWorld(_v1.copy(V.prostateCentreLps));
  const k = 5;
  V.world.scale.setScalar(k);
  V.world.position.set(0, 1.3, -0.45).sub(c.multiplyScalar(k));
  V.world.updateMatrixWorld(true);
  showXrLabels(true);
  showGizmo();
  setStatus('in VR');
}

/** In a headset the labels are sprites (sized for the scene's scale); on the screen, DOM labels. */
function showXrLabels(inXr) {
  const groups = V.measurements.map((m) => m.group);
  if (ruler.group) groups.push(ruler.group);
  for (const g of groups) {
    const sprite = g.userData.label;
    if (!sprite) continue;
    sprite.visible = inXr;
    localLabelScale(V.preop, sprite);
  }
  V.labels.setHidden(inXr);
}

function onSessionEnd() {
  V.xr.session = null;
  V.world.matrix.copy(xrState.worldBefore);
  V.world.matrix.decompose(V.world.position, V.world.quaternion, V.world.scale);
  showXrLabels(false);
  showGizmo();
  $('btn-vr').textContent = 'Enter VR';
  setStatus('left VR');
}

async function initVRButton() {
  const btn = $('btn-vr');
  if (params.get('xr') === 'emulate') {
    // Headset emulation (iwer): try the VR interaction on a workstation, and the tests drive it.
    const { XRDevice, metaQuest3 } = await import('iwer');
    const device = new XRDevice(metaQuest3);
    // One small view: an emulated headset is for trying the interaction, not for its optics.
    device.stereoEnabled = false;
    device.installRuntime({ forceInstall: true });
    V.renderer.xr.setFramebufferScaleFactor(0.25);
    V.xr.device = device;
  }
  if (!navigator.xr) {
    $('vr-note').textContent = window.isSecureContext ? 'This browser has no WebXR.' : 'WebXR needs https (ralpmr view --tls) or localhost.';
    return;
  }
  const ok = await navigator.xr.isSessionSupported('immersive-vr').catch(() => false);
  if (!ok) { $('vr-note').textContent = 'No VR headset available to this browser.'; return; }
  btn.disabled = false;
  btn.onclick = async () => {
    if (V.xr.session) { await V.xr.session.end(); return; }
    const session = await navigator.xr.requestSession('immersive-vr', { optionalFeatures: ['local-floor'] });
    V.renderer.xr.setReferenceSpaceType('local-floor');
    await V.renderer.xr.setSession(session);
    btn.textContent = 'Exit VR';
  };
}

// ------------------------------------------------------------------------------------------ loop

function render() {
  V.frames++;
  if (V.xr.session) {
    xrFrame();
    V.renderer.render(V.scene, V.camera);
    return;
  }
  const camera = V.endoscopeMode ? V.endoCam : V.camera;
  V.renderer.render(V.scene, camera);
  V.labels.update(camera, V.renderer.domElement);
}

// ------------------------------------------------------------------------------------------ pages

function crumbs(parts) {
  $('crumbs').innerHTML = parts.map(([t, href]) => (href ? `<a href="${href}">${esc(t)}</a>` : esc(t))).join(' / ');
}

async function showCase(caseId, captureId) {
  $('app').hidden = false;
  initRenderer();
  const c = await api.json(`/api/cases/${encodeURIComponent(caseId)}`);
  const preop = c.preop;
  let sceneUrl;
  if (captureId) {
    crumbs([[c.display_name, caseUrl(caseId)], [captureId, null]]);
    document.title = `${captureId} · ${c.display_name} · ralpmr`;
    const cap = await api.json(`/api/cases/${encodeURIComponent(caseId)}/captures/${encodeURIComponent(captureId)}`);
    V.registration = cap.registration;
    sceneUrl = `${BASE}/api/cases/${encodeURIComponent(caseId)}/captures/${encodeURIComponent(captureId)}/scene.glb`;
    showInfo(cap.registration);
    const img = $('overlay-img');
    img.dataset.src = `${BASE}/api/cases/${encodeURIComponent(caseId)}/captures/${encodeURIComponent(captureId)}/overlay.png`;
    img.src = img.dataset.src;
    img.hidden = false;
    img.alt = 'overlay.png of this capture';
  } else {
    crumbs([[c.display_name, null]]);
    document.title = `${c.display_name} · ralpmr`;
    if (!c.has_planning_scene) throw new Error('this case has no planning scene yet: run ralpmr preop');
    sceneUrl = `${BASE}/api/cases/${encodeURIComponent(caseId)}/preop/scene.glb`;
    $('sec-info').querySelector('h2').textContent = 'Case';
    const caps = c.captures.map((k) => `<a href="${captureUrl(caseId, k.id)}">${esc(k.id)}</a> <span class="status-${esc(k.status)}">${esc(k.status)}</span>`);
    $('info').innerHTML = `<dt>case</dt><dd>${esc(caseId)}</dd><dt>captures</dt><dd>${caps.join('<br>') || '–'}</dd>`;
    $('btn-endoscope').disabled = true;
  }
  await loadScene(sceneUrl);
  V.preopParent = V.pivot.parent;
  if (preop) {
    showMeasurements(preop.measurements);
    if (preop.mri_volume && !WITHOUT.has('mri')) {
      const t = preop.tumor_centroid_mri || null;
      await loadMri(caseId, preop.mri_volume, t);
      if (captureId) { $('mri-show').checked = false; activatePlane('axial'); }
    }
  }
  if (captureId) {
    $('sec-align').hidden = false;
    if (!WITHOUT.has('gizmo')) initGizmo();
    showHistory(V.registration);
  }
  initXR();
  await initVRButton();
  $('btn-endoscope').onclick = () => enterEndoscopeView();
  $('btn-reset').onclick = () => frameAll();
  $('btn-measure').onclick = () => {
    ruler.active = !ruler.active;
    $('btn-measure').classList.toggle('on', ruler.active);
    $('measure-out').textContent = ruler.active ? 'click two points on the models' : '';
    if (!ruler.active) rulerClear();
  };
  V.renderer.domElement.addEventListener('click', onCanvasClick);
  frameAll();
  if (captureId && V.endoscope && params.get('view') !== 'overview') enterEndoscopeView();
  if (WITHOUT.has('panel')) for (const id of ['topbar', 'panel', 'overlay-img']) $(id).style.visibility = 'hidden';
  V.renderer.setAnimationLoop(render);
  // Ready once the first frame is on screen.
  await new Promise((res) => requestAnimationFrame(() => requestAnimationFrame(res)));
  V.firstFrameMs = performance.now();
  setStatus(captureId ? 'capture loaded' : 'case loaded');
  V.ready = true;
}

/** Start or stop the render loop (the benchmark measures one page at a time). */
function setLoop(on) { V.renderer.setAnimationLoop(on ? render : null); }

Object.assign(V, { setLoop, markDirty, enterEndoscopeView, leaveEndoscopeView, frameAll, setSlice, activatePlane, saveAlignment, revertTo,
  currentTransform, correction, setLocked, setOpacity, rulerAdd, rulerClear, xrState });

(async () => {
  try {
    if (route.kind === 'index') await showIndex();
    else await showCase(route.caseId, route.captureId);
  } catch (e) {
    V.error = String(e && e.message || e);
    setStatus(V.error, 'bad');
    console.error(e);
  }
})();
