// MR planes: the pre-op MR volume (pixels only, no header) as axial / sagittal / coronal textured
// planes under `preop` (patient LPS mm), so they move with the alignment; a slider moves through it.
import * as THREE from 'three';
import { $, BASE, V, api } from './core.js';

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

export { activatePlane, loadMri, setSlice };
