// The scene: the capture's or case's scene.glb, the alignment pivot between `preop` and its parent,
// the transforms read from it, and the structure list (visibility, opacity).
//
// Frames: the capture scene's `camera` node maps the OpenCV left camera (mm) to glTF metres; its
// child `preop` carries T_mri_to_camera and holds the structures in patient LPS mm.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { $, V, esc, matrixFromRows, rowsOf } from './core.js';

// Scratch objects (never allocate per frame).
const _m1 = new THREE.Matrix4();
const _box = new THREE.Box3();

// ------------------------------------------------------------------------------------------ scene

async function loadScene(url) {
  installScene(await fetchScene(url));
}

/** Fetch and parse a scene.glb (nothing on screen changes yet). */
function fetchScene(url) {
  return new GLTFLoader().loadAsync(url);
}

/** Put a parsed scene on screen as the page's scene: its `preop` under a new alignment pivot, its structure list. */
function installScene(gltf) {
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

/** Capture nodes that are not pre-op structures, listed after them, with their labels. */
const OWN_LABELS = { stereo_surface: 'Stereo surface', masked_points: 'Masked points (not fitted)' };

function organColor(obj) {
  const m = obj.material;
  return m && m.color ? '#' + m.color.getHexString() : '#888';
}

/**
 * Bring pre-op structures (*nodes*, patient LPS mm: the planning scene's) into this capture scene's `preop`
 * node at the pose *T* (rows, T_mri_to_camera), the pivot again about their prostate: a failed capture's scene
 * has none, and its manual alignment starts them at the scene prior's pose.
 */
function adoptStructures(nodes, T) {
  const preop = V.preop;
  V.preopParent.add(preop); // out of the old pivot, which was centred on nothing
  V.pivot.removeFromParent();
  for (const o of nodes) preop.add(o);
  matrixFromRows(T).decompose(preop.position, preop.quaternion, preop.scale);
  preop.updateMatrix();
  preop.visible = true;
  V.world.updateMatrixWorld(true);
  insertPivot();
  buildStructureList(V.gltf.scene, nodes);
}

function buildStructureList(root, preopNodes = null) {
  const tbody = $('structures').querySelector('tbody');
  tbody.innerHTML = '';
  const items = [];
  if (!preopNodes) preopNodes = V.preop ? V.preop.children.filter((o) => o.name && (o.isMesh || o.isLine || o.isLineSegments)) : [];
  for (const o of preopNodes) items.push(o);
  // The stereo surface, then the points scene understanding kept out of the fit (instruments, fat, ...).
  for (const name of Object.keys(OWN_LABELS)) {
    const o = root.getObjectByName(name);
    if (o) items.push(o);
  }
  V.structures = items;
  for (const o of items) {
    const label = (o.userData && o.userData.display_name) || OWN_LABELS[o.name] || o.name;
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

/**
 * Replace the scene on screen by *gltf* (a live page's new capture of the same case): what belongs to
 * the case, not the capture — the distances and the MR planes, in patient LPS under `preop` — moves to
 * the new `preop` as it is; the old scene's GPU buffers and textures are freed.
 */
function replaceScene(gltf) {
  const old = V.gltf.scene;
  const caseOwned = [...V.measurements.map((m) => m.group), ...(V.mri ? Object.values(V.mri.planes).map((p) => p.mesh) : [])];
  old.removeFromParent();
  installScene(gltf);
  for (const o of caseOwned) V.preop.add(o);
  old.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    for (const m of o.material ? [].concat(o.material) : []) {
      for (const t of Object.values(m)) if (t && t.isTexture) t.dispose();
      m.dispose();
    }
  });
}

function setOpacity(o, a) {
  const m = o.material;
  if (!m) return;
  m.opacity = a;
  const t = a < 0.999;
  if (m.transparent !== t) { m.transparent = t; m.needsUpdate = true; }
  m.depthWrite = !t;
}

export { adoptStructures, correction, currentTransform, fetchScene, loadScene, replaceScene, setOpacity, setPivotMatrix };
