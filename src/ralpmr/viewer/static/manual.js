// Manual alignment of a failed capture: the automatic registration rejected its pose, so the capture
// scene has no structures. "Align manually" brings the case's pre-op models (the planning scene's)
// into the capture's `preop` node at the scene prior's pose — where the registration started, never
// the rejected pose — and hands them to the gizmo and the controllers. The first save sends
// `from_prior`, so the pipeline applies the correction to that same pose (ralpmr nudge --from-prior).
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { enableAlignment, showInfo } from './alignment.js';
import { $, BASE, V, api, esc, route, setStatus } from './core.js';
import { adoptStructures } from './scene.js';

const capturePath = () =>
  `/api/cases/${encodeURIComponent(route.caseId)}/captures/${encodeURIComponent(route.captureId)}`;

/** The banner while the models sit where the surgeon put them and nothing is saved: manual, unverified. */
function manualBanner(reg) {
  const banner = $('banner');
  banner.className = 'manual';
  banner.innerHTML = 'Manual alignment, not verified: the automatic registration failed' +
    `${reg.reason ? ` <span class="why">(${esc(reg.reason)})</span>` : ''}. ` +
    '<span class="why">The models start at the scene prior\'s pose (where the registration started), not at a ' +
    'registered pose: move or rotate them onto the view and Save alignment. Nothing here is aligned until then.</span>';
  banner.hidden = false;
}

/** Fetch the scene prior's pose and the planning scene's structures; put them in the capture scene; unlock. */
async function startManualAlignment() {
  const button = $('btn-align-manual');
  button.disabled = true;
  setStatus('loading the pre-op models at the scene prior\'s pose…');
  try {
    const [prior, gltf] = await Promise.all([
      api.json(`${capturePath()}/prior`),
      new GLTFLoader().loadAsync(`${BASE}/api/cases/${encodeURIComponent(route.caseId)}/preop/scene.glb`),
    ]);
    const planning = gltf.scene.getObjectByName('preop');
    const nodes = planning ? planning.children.filter((o) => o.name && (o.isMesh || o.isLine || o.isLineSegments)) : [];
    if (!nodes.length) throw new Error('the case\'s planning scene has no pre-op structures');
    adoptStructures(nodes, prior.T_mri_to_camera);
    V.manual = { startedFrom: prior.started_from, T_start: prior.T_mri_to_camera };
    manualBanner(V.registration);
    showInfo(V.registration);
    $('manual-row').hidden = true;
    $('align-note').textContent = 'Manual alignment from the scene prior: Move (W) or Rotate (E) the models onto the ' +
      'view, then Save alignment (a new history entry; the automatic result stays). Discard returns to the prior.';
    enableAlignment();
    setStatus('manual alignment: the models are at the scene prior\'s pose, not aligned', 'bad');
  } catch (e) {
    button.disabled = false;
    setStatus(`manual alignment failed: ${e.message}`, 'bad');
    throw e;
  }
}

/** Offer manual alignment on a failed capture's page (only where the case has pre-op models to bring in). */
function offerManualAlignment(hasPlanningScene) {
  if (!hasPlanningScene) {
    $('align-note').insertAdjacentHTML('beforeend', ' This case has no planning scene to bring the models from: ' +
      'run <code>ralpmr preop CASE</code> first.');
    return;
  }
  $('manual-row').hidden = false;
  $('btn-align-manual').onclick = () => startManualAlignment().catch(() => {}); // the status line says why
}

export { manualBanner, offerManualAlignment, startManualAlignment };
