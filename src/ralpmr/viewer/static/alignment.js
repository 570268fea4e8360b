// Manual alignment: the transform gizmo (only while Move or Rotate is chosen), lock, Save alignment
// (T_correction to the API, recorded as `ralpmr nudge` does), undo to an earlier entry, the history.
import * as THREE from 'three';
import { TransformControls } from 'three/addons/controls/TransformControls.js';
import { $, V, WITHOUT, api, esc, hooks, matrixFromRows, route, setStatus } from './core.js';
import { correction, setPivotMatrix } from './scene.js';

// Scratch objects (never allocate per frame).
const _m1 = new THREE.Matrix4();

// ------------------------------------------------------------------------------------------ alignment

function markDirty() {
  V.dirty = true;
  $('btn-save').disabled = false;
  $('btn-discard').disabled = false;
}

function initGizmo() {
  // The gizmo exists from the start but is attached (and its helper in the scene) only while Move or
  // Rotate is chosen: an unused gizmo's ~20 visible handles are transparent draw calls every frame.
  // made after the page entered the endoscope view (a manual alignment's), it works with that view's camera
  const gizmo = new TransformControls(V.endoscopeMode ? V.endoCam : V.camera, V.renderer.domElement);
  gizmo.setSize(0.6);
  gizmo.addEventListener('dragging-changed', (e) => { V.orbit.enabled = !e.value && !V.endoscopeMode; });
  gizmo.addEventListener('objectChange', markDirty);
  V.gizmo = gizmo;
  updateGizmoOnChange(gizmo);
  $('btn-move').onclick = () => setTool(V.tool === 'translate' ? null : 'translate');
  $('btn-rotate').onclick = () => setTool(V.tool === 'rotate' ? null : 'rotate');
  $('lock').addEventListener('change', (e) => setLocked(e.target.checked));
  $('btn-save').onclick = () => saveAlignment().catch(() => {}); // the status line says why
  // A manual alignment's start (the scene prior) is itself unsaved: Save stays on after Discard.
  $('btn-discard').onclick = () => { setPivotMatrix(V.pivotStart.clone()); V.dirty = false; $('btn-save').disabled = !V.manual; $('btn-discard').disabled = true; };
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
  hooks.hud(on ? 'models locked' : 'models unlocked');
}

/** The history entry this page shows as current: the server refuses a change if another page has saved since. */
function baseEntry() {
  const n = (V.registration.history || []).length;
  return n ? { base_entry: n - 1 } : {};
}

async function saveAlignment() {
  if (!V.registration || !V.aligned) return null;
  if (!V.dirty && !V.manual) { setStatus('no change to save'); hooks.hud('no change to save'); return null; }
  const t0 = performance.now();
  // A manual alignment's first save: the correction is from the scene prior's pose, where the pipeline applies it.
  const body = { T_correction: correction(), ...baseEntry(), ...(V.manual ? { from_prior: true } : {}) };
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
    hooks.hud('alignment saved');
    return registration;
  } catch (e) {
    setStatus(`save failed: ${e.message}`, 'bad');
    hooks.hud('save failed');
    $('btn-save').disabled = false;
    throw e;
  }
}

async function revertTo(entry) {
  const { registration } = await api.json(
    `/api/cases/${encodeURIComponent(route.caseId)}/captures/${encodeURIComponent(route.captureId)}/revert`,
    { method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ to_entry: entry, ...baseEntry() }) });
  afterChange(registration);
  setStatus(`restored entry ${entry} (new entry ${registration.history.length - 1})`, 'ok');
  return registration;
}

function afterChange(reg, t0 = null) {
  V.registration = reg;
  V.manual = null; // saved: the pose is now the capture's own (a correction of a failed registration says so)
  if (reg.status === 'ok' && reg.status_auto === 'failed') showManuallyAligned(reg);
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
    if (i === 0 && e.action === 'automatic' && (reg.status_auto || reg.status) === 'failed') {
      // its pose was rejected: the capture API refuses to restore it (409), so the page does not offer it
      li.insertAdjacentHTML('beforeend', ' <span class="hint">(failed: not restorable)</span>');
    } else if (i < h.length - 1) {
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
  // The registration's own error model (docs/registration.md); a correction keeps the automatic fit's figures.
  const failedAuto = reg.status_auto === 'failed' || (V.manual && st === 'failed');
  const fit = failedAuto ? 'the rejected automatic fit' : 'automatic fit';
  const auto = (reg.history || []).length > 1 || V.manual ? ` <span class="hint">(${fit})</span>` : '';
  const num = (v, d) => (v != null && Number.isFinite(Number(v)) ? Number(v).toFixed(d) : null);
  const tre = num(reg.predicted_tre_mm, 1), rot = num(reg.predicted_rotation_deg, 1), conf = num(100 * reg.confidence, 0);
  const rows = [
    ['status', `<span class="status-${esc(st)}">${esc(st)}</span>${reg.reason ? ' · ' + esc(reg.reason) : ''}` +
      (reg.status_auto === 'failed' && st === 'ok' ? ' <span class="hint">(automatic: failed)</span>' : '')],
    ...(V.manual ? [['pose', '<span class="status-warning">manual, not verified</span> · from the scene prior, unsaved']] : []),
    ['predicted error', tre !== null ? `tumour ${tre} mm · rotation ${rot ?? '–'}°${auto}` : '–'],
    ['confidence', reg.confidence != null ? `${conf} % <span class="hint">(tumour error &lt; 2 mm)</span>` : '–'],
    ['residual', reg.mean_residual_mm != null ? `${Number(reg.mean_residual_mm).toFixed(2)} mm mean` : '–'],
    ['inliers', reg.inlier_fraction != null ? `${(100 * reg.inlier_fraction).toFixed(0)} %` : '–'],
    // the entries after the automatic one (a capture never corrected has 0, not its one automatic entry)
    ['corrections', String(Math.max(0, (reg.history || []).length - 1))],
  ];
  dl.innerHTML = rows.map(([k, v]) => `<dt>${k}</dt><dd>${v}</dd>`).join('');
}

/**
 * A capture whose registration is not `ok`: its pose is not to be trusted, so nothing that depends on
 * it is drawn (the pipeline already leaves the structures out of such a scene; the distances, the MR
 * plane and any structure are hidden here too), nothing can be moved or saved, and a banner says why.
 */
function showNotAligned(reg) {
  V.aligned = false;
  if (V.preop) V.preop.visible = false;
  for (const m of V.measurements) m.group.visible = false;
  for (const cb of document.querySelectorAll('#measurements input, #mri-show')) { cb.checked = false; cb.disabled = true; }
  setLocked(true);
  for (const id of ['lock', 'btn-move', 'btn-rotate', 'btn-save', 'btn-discard']) $(id).disabled = true;
  const banner = $('banner');
  banner.className = '';
  banner.innerHTML = `Registration ${esc(reg.status || 'unknown')}: the MRI models are not shown` +
    `${reg.reason ? ` <span class="why">— ${esc(reg.reason)}</span>` : ''}`;
  banner.hidden = false;
  const note = $('align-note');
  note.innerHTML = 'Nothing aligned to correct: the automatic pose was rejected, so the models, distances and MR ' +
    'plane are not drawn. <b>Align manually</b> brings the pre-op models in at the scene prior\'s pose (where the ' +
    'registration started) to be moved onto the view and saved; from the command line, ' +
    '<code>ralpmr nudge CASE CAPTURE --from-prior</code> or <code>--use-registration REG.json</code>.';
  note.hidden = false;
}

/** Undo :func:`showNotAligned`: a live page that showed a failed capture opens an ok one in place. */
function showAligned() {
  V.aligned = true;
  $('banner').hidden = true;
  $('banner').className = '';
  $('align-note').hidden = true;
  $('manual-row').hidden = true;
  for (const id of ['lock', 'btn-move', 'btn-rotate', 'mri-show']) $(id).disabled = false;
  for (const cb of document.querySelectorAll('#measurements input')) { cb.disabled = false; cb.checked = true; }
  for (const m of V.measurements) m.group.visible = true;
  setLocked(false);
}

/** Alignment on a capture that had none (manual alignment of a failed one): unlock, the gizmo, Save on. */
function enableAlignment() {
  V.aligned = true;
  for (const id of ['lock', 'btn-move', 'btn-rotate']) $(id).disabled = false;
  for (const cb of document.querySelectorAll('#measurements input, #mri-show')) cb.disabled = false;
  if (!V.gizmo && !WITHOUT.has('gizmo')) initGizmo();
  setLocked(false);
  $('btn-save').disabled = false; // the start itself is unsaved
}

/** The banner of a capture whose pose is a manual alignment of a failed registration (after a save, or on load). */
function showManuallyAligned(reg) {
  const h = reg.history || [];
  const last = [...h].reverse().find((e) => e.action !== 'automatic') || {};
  const who = [last.user, last.source].filter(Boolean).join(' · ');
  const when = (last.time_utc || '').replace('T', ' ').replace('+00:00', 'Z');
  const banner = $('banner');
  banner.className = 'manual';
  banner.innerHTML = `Manually aligned${who ? ` by ${esc(who)}` : ''}${when ? `, ${esc(when)}` : ''}; ` +
    'the automatic registration failed' +
    `${reg.reason_auto ? ` <span class="why">(${esc(reg.reason_auto)})</span>` : ''}` +
    '<span class="why">: the pose is the surgeon\'s, not a verified registration.</span>';
  banner.hidden = false;
}

export { enableAlignment, initGizmo, markDirty, revertTo, saveAlignment, setLocked, showAligned, showGizmo, showHistory, showInfo,
  showManuallyAligned, showNotAligned };
