// Measurements: the nerve-sparing distances from preop.json drawn as lines with labels, the
// point-to-point ruler (mouse clicks or the controller trigger) and what a ray can pick.
import * as THREE from 'three';
import { $, V, WITHOUT, esc, hooks, setStatus } from './core.js';

// Scratch objects (never allocate per frame).
const _v1 = new THREE.Vector3();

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

/** What a distance label says on the view: to what (capsule, left or right bundle), and from which tumour if several. */
function labelText(m, several) {
  const to = m.kind === 'capsule' ? 'capsule' : ({ nvb_left: 'NVB L', nvb_right: 'NVB R' }[m.to] || m.to || m.name);
  const from = several ? `${String(m.from).replace(/^tumor_/, 'T')} → ` : '';
  return `${from}${to} ${m.distance_mm.toFixed(1)} mm`;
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
    const several = new Set(list.map((x) => x.from)).size > 1;
    const group = drawMeasurement(a, b, labelText(m, several), color, V.measurements.length);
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
    hooks.hud(`${ruler.distance.toFixed(1)} mm`);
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

export { localLabelScale, onCanvasClick, pickables, raycaster, ruler, rulerAdd, rulerClear, showMeasurements, textSprite };
