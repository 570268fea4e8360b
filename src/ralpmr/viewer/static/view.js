// The renderer, the two cameras (Overview: orbit; Endoscope view: the capture's glTF camera with
// the endoscope's own intrinsics) and the canvas size; one head light follows the active camera.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { ScreenLabels } from './labels.js';
import { $, V } from './core.js';

// Scratch objects (never allocate per frame).
const _v1 = new THREE.Vector3();
const _v2 = new THREE.Vector3();
const _box = new THREE.Box3();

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

export { enterEndoscopeView, frameAll, initRenderer, leaveEndoscopeView };
