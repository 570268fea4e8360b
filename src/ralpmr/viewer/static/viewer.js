// ralpmr viewer: a case's planning scene or a capture's scene, MR planes, nerve-sparing distances,
// manual alignment (gizmo / WebXR controllers) saved through the API as `ralpmr nudge` records it.
// This module opens the page for the route and runs the render loop; the pieces are ES modules
// beside it (core, view, scene, mri, measure, alignment, xr, labels), served as they are.
// The render loop allocates nothing: every vector and matrix it uses is made once, at load.
import {
  initGizmo, markDirty, revertTo, saveAlignment, setLocked, showAligned, showGizmo, showHistory, showInfo, showManuallyAligned,
  showNotAligned,
} from './alignment.js';
import { $, BASE, V, WITHOUT, api, captureUrl, caseUrl, esc, hooks, params, route, setStatus } from './core.js';
import { offerManualAlignment, startManualAlignment } from './manual.js';
import { onCanvasClick, ruler, rulerAdd, rulerClear, showMeasurements } from './measure.js';
import { activatePlane, loadMri, setSlice } from './mri.js';
import { startFollowing } from './follow.js';
import { correction, currentTransform, fetchScene, loadScene, replaceScene, setOpacity } from './scene.js';
import { enterEndoscopeView, frameAll, initRenderer, leaveEndoscopeView } from './view.js';
import { initVRButton, initXR, xrFrame, xrState } from './xr.js';

async function showIndex() {
  $('index').hidden = false;
  const cases = await api.json('/api/cases');
  const ul = $('case-list');
  if (!cases.length) ul.innerHTML = '<li>No cases yet: run <code>ralpmr demo</code> or <code>ralpmr preop CASE</code>.</li>';
  for (const c of cases) {
    const li = document.createElement('li');
    const status = c.capture_status || {};
    const damaged = c.damaged || {}; // listed, not hidden: the mark says what is wrong, the capture's page too
    const caps = c.captures.map((k) => `<li><a class="capture-link" href="${captureUrl(c.id, k)}">${esc(k)}</a>` +
      (status[k] ? ` <span class="status-${esc(status[k])}"${damaged[k] ? ` title="${esc(damaged[k])}"` : ''}>${esc(status[k])}</span>` : '') +
      '</li>').join('');
    li.innerHTML = `<a class="case-link" href="${caseUrl(c.id)}"><b>${esc(c.display_name)}</b></a>` +
      ` <span class="hint">${esc(c.id)} · ${c.has_preop ? 'pre-op models' : 'no pre-op yet'} · ${c.captures.length} capture(s)</span>` +
      ` · <a class="live-link" href="${caseUrl(c.id)}/live" title="The newest capture, and each new one as it is written">live</a>` +
      (caps ? `<ul>${caps}</ul>` : '');
    ul.appendChild(li);
  }
  setStatus(`${cases.length} case(s)`);
  window.ralpmrViewer = { ready: true, route };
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

/** F or Home frames every structure again (Overview), as in most 3D viewers; not while typing in a field. */
function onViewKey(ev) {
  const tag = ev.target && ev.target.tagName;
  if (tag === 'INPUT' || tag === 'SELECT' || tag === 'TEXTAREA' || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  if (ev.key === 'f' || ev.key === 'F' || ev.key === 'Home') frameAll();
}


function crumbs(parts) {
  $('crumbs').innerHTML = parts.map(([t, href]) => (href ? `<a href="${href}">${esc(t)}</a>` : esc(t))).join(' / ');
}

function captureApi(caseId, captureId) {
  return `${BASE}/api/cases/${encodeURIComponent(caseId)}/captures/${encodeURIComponent(captureId)}`;
}

/** A capture's title, panel and overlay (at open, and for each capture a live page opens in place). */
function showCaptureInfo(c, captureId, cap) {
  crumbs([[c.display_name, caseUrl(route.caseId)], [captureId, null]]);
  document.title = `${captureId} · ${c.display_name} · ralpmr`;
  V.registration = cap.registration;
  showInfo(cap.registration);
  const img = $('overlay-img');
  img.dataset.src = `${captureApi(route.caseId, captureId)}/overlay.png`;
  img.src = img.dataset.src;
  img.hidden = false;
  img.alt = 'overlay.png of this capture';
}

/** The alignment section for the capture's registration: only an `ok` one places the models (a failed one's pose is unreliable or absent). */
function showAlignmentState() {
  $('sec-align').hidden = false;
  V.manual = null;
  if (V.registration.status !== 'ok') {
    showNotAligned(V.registration);
    offerManualAlignment(V.caseSummary.has_planning_scene && !WITHOUT.has('gizmo')); // the surgeon aligns it by eye
  } else {
    if (!V.aligned) showAligned();
    V.aligned = true;
    if (V.gizmo) showGizmo();
    else if (!WITHOUT.has('gizmo')) initGizmo();
    if (V.registration.status_auto === 'failed') showManuallyAligned(V.registration);
  }
  showHistory(V.registration);
}

async function showCase(caseId, captureId) {
  $('app').hidden = false;
  initRenderer();
  const c = await api.json(`/api/cases/${encodeURIComponent(caseId)}`);
  V.caseSummary = c;
  const preop = c.preop;
  let sceneUrl;
  if (captureId) {
    const cap = await api.json(`/api/cases/${encodeURIComponent(caseId)}/captures/${encodeURIComponent(captureId)}`);
    showCaptureInfo(c, captureId, cap);
    sceneUrl = `${captureApi(caseId, captureId)}/scene.glb`;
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
  if (captureId) showAlignmentState();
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
  // Arrow keys pan (three.js's examples) while the view has the focus (a click on it), not while a slider has it.
  V.renderer.domElement.tabIndex = 0;
  V.orbit.listenToKeyEvents(V.renderer.domElement);
  window.addEventListener('keydown', onViewKey);
  V.renderer.domElement.addEventListener('wheel', onEndoscopeGesture, { passive: true });
  V.renderer.domElement.addEventListener('pointermove', onEndoscopeGesture);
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

/**
 * Open capture *captureId* of this case in place of the one shown (a live page: no reload, so a VR
 * session, the view and the MR planes stay). The new scene is fetched and parsed before anything on
 * screen changes; resolves once it is drawn.
 */
async function swapCapture(captureId) {
  const caseId = route.caseId;
  const t = [performance.now()];
  const cap = await api.json(`/api/cases/${encodeURIComponent(caseId)}/captures/${encodeURIComponent(captureId)}`);
  t.push(performance.now());
  const gltf = await fetchScene(`${captureApi(caseId, captureId)}/scene.glb`);
  t.push(performance.now());
  if (V.ruler) rulerClear();
  replaceScene(gltf);
  V.preopParent = V.pivot.parent;
  route.captureId = captureId;
  history.replaceState(null, '', captureUrl(caseId, captureId) + location.search);
  showCaptureInfo(V.caseSummary, captureId, cap);
  V.dirty = false;
  $('btn-save').disabled = true;
  $('btn-discard').disabled = true;
  showAlignmentState();
  if (V.endoscopeMode) enterEndoscopeView();
  V.labels.markStale();
  t.push(performance.now());
  await new Promise((res) => requestAnimationFrame(() => requestAnimationFrame(res)));
  t.push(performance.now());
  // Where an open in place goes (ms; benchmarks/live_view.py prints it).
  V.swapMs = { registration: t[1] - t[0], scene: t[2] - t[1], install: t[3] - t[2], drawn: t[4] - t[3] };
}
hooks.openCapture = (id) => (route.kind === 'capture' && V.ready ? swapCapture(id) : null);

/** A wheel or a drag in the endoscope view does nothing (the endoscope does not orbit): say where orbiting is. */
function onEndoscopeGesture(ev) {
  if (!V.endoscopeMode || V.tool || ruler.active || (ev.type === 'pointermove' && !ev.buttons)) return;
  setStatus('the endoscope view is the camera\'s own: Overview (or F) to orbit and zoom');
}

/** The page could not open (an unknown case or capture, a scene that does not load): say so in its place. */
function showPageError(message) {
  $('app').hidden = true;
  $('index').hidden = true;
  const box = $('page-error');
  const what = route.captureId ? `capture ${route.captureId} of case ${route.caseId}` : route.caseId ? `case ${route.caseId}` : 'the case list';
  box.querySelector('h1').textContent = `Cannot open ${what}`;
  box.querySelector('.why').textContent = message;
  if (route.captureId) {
    const back = $('page-error-back');
    back.href = caseUrl(route.caseId);
    back.textContent = `case ${route.caseId}`;
  }
  box.hidden = false;
}

/** Start or stop the render loop (the benchmark measures one page at a time). */
function setLoop(on) { V.renderer.setAnimationLoop(on ? render : null); }

Object.assign(V, { setLoop, markDirty, enterEndoscopeView, leaveEndoscopeView, frameAll, setSlice, activatePlane, saveAlignment, revertTo, startManualAlignment,
  currentTransform, correction, setLocked, setOpacity, rulerAdd, rulerClear, xrState });

(async () => {
  try {
    if (route.kind !== 'index' && params.get('follow')) startFollowing();
    if (route.kind === 'index') await showIndex();
    else await showCase(route.caseId, route.captureId);
  } catch (e) {
    V.error = String(e && e.message || e);
    setStatus(V.error, 'bad');
    showPageError(V.error);
    console.error(e);
  }
})();
