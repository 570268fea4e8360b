// The viewer's shared state and small helpers: the page's base URL, its route, the API client, the
// status line and the one state object `V` (window.ralpmrViewer: the tests and the benchmark read it).
import * as THREE from 'three';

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

const V = {
  route, ready: false, errors: [], frames: 0,
  renderer: null, scene: null, world: null, camera: null, endoCam: null, orbit: null, gizmo: null, tool: null,
  gltf: null, preop: null, pivot: null, pivotStart: new THREE.Matrix4(), structures: [],
  endoscope: null, endoscopeMode: false, endoViewport: null,
  mri: null, measurements: [], lastSaveMs: null, registration: null, aligned: true, dirty: false, locked: false,
  xr: { session: null, device: null },
};
window.ralpmrViewer = V;

function rowsOf(m) {
  const e = m.elements; // column-major
  return [[e[0], e[4], e[8], e[12]], [e[1], e[5], e[9], e[13]], [e[2], e[6], e[10], e[14]], [e[3], e[7], e[11], e[15]]];
}
function matrixFromRows(r) {
  return new THREE.Matrix4().set(...r[0], ...r[1], ...r[2], ...r[3]);
}


/**
 * Late-bound calls into later modules (no import cycle): xr.js sets `hud`, the headset message;
 * viewer.js sets `openCapture(id)`, which opens a capture of this case in place (a promise, or null
 * where the page cannot: the case page, a page still loading).
 */
const hooks = { hud: (_text) => {}, openCapture: (_id) => null };

export { $, BASE, V, WITHOUT, api, captureUrl, caseUrl, esc, hooks, matrixFromRows, params, route, rowsOf, setStatus };
