// WebXR: Enter VR (or the iwer headset emulation with ?xr=emulate), controllers that grab and turn
// the pre-op group, scale the scene with both grips, drag the MR plane, measure, save and lock.
import * as THREE from 'three';
import { markDirty, saveAlignment, setLocked, showGizmo } from './alignment.js';
import { $, V, hooks, params, setStatus } from './core.js';
import { localLabelScale, pickables, raycaster, ruler, rulerAdd, textSprite } from './measure.js';
import { setSlice } from './mri.js';

// Scratch objects (never allocate per frame).
const _v1 = new THREE.Vector3();
const _v2 = new THREE.Vector3();
const _v3 = new THREE.Vector3();
const _m1 = new THREE.Matrix4();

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
  hooks.hud = hud;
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

export { initVRButton, initXR, xrFrame, xrState };
