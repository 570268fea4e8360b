// Measurement labels (mm) as DOM elements over the canvas, placed again only when the camera, a
// label's model or its visibility changed: a label on the screen costs no draw call, and a frame in
// which nothing moved costs a few matrix comparisons (benchmarks/viewer.py, `?without=labels`).
// In a headset the DOM is not seen: there the measurement groups show their sprites (measure.js, xr.js).
import * as THREE from 'three';

const _p = new THREE.Vector3();

export class ScreenLabels {
  /** @param {HTMLElement} container an element over the canvas (same offset parent). */
  constructor(container) {
    this.container = container;
    this.entries = [];
    this.stale = true;
    this.camera = null;
    this.cameraWorld = new THREE.Matrix4();
    this.projection = new THREE.Matrix4();
  }

  /**
   * A label at *anchor* (in *group*'s frame) with *text*, in CSS colour *color*. On the screen a
   * label that would cover another is moved up above it; *stack* is kept for the headset's sprites.
   */
  add(group, anchor, text, color, stack = 0) {
    const el = document.createElement('div');
    el.className = 'mlabel';
    el.textContent = text;
    el.style.color = color;
    el.hidden = true;
    this.container.appendChild(el);
    const entry = { group, anchor: anchor.clone(), el, stack, shown: false, world: new THREE.Matrix4() };
    this.entries.push(entry);
    this.stale = true;
    return entry;
  }

  /** Remove the labels of *group*. */
  remove(group) {
    for (let i = this.entries.length - 1; i >= 0; i--) {
      if (this.entries[i].group !== group) continue;
      this.entries[i].el.remove();
      this.entries.splice(i, 1);
    }
  }

  /** Place every label again on the next update (the canvas was resized or moved). */
  markStale() { this.stale = true; }

  /** Show or hide all labels (hidden in a headset session). */
  setHidden(hidden) {
    this.container.hidden = hidden;
    this.stale = true;
  }

  /** Per frame, after rendering with *camera* into *canvas*: place the labels only if anything changed. */
  update(camera, canvas) {
    const entries = this.entries;
    if (!entries.length || this.container.hidden) return;
    let changed = this.stale || camera !== this.camera || !camera.matrixWorld.equals(this.cameraWorld) ||
      !camera.projectionMatrix.equals(this.projection);
    for (let i = 0; i < entries.length && !changed; i++) {
      const e = entries[i];
      changed = isShown(e.group) !== e.shown || !e.group.matrixWorld.equals(e.world);
    }
    if (!changed) return;
    this.stale = false;
    this.camera = camera;
    this.cameraWorld.copy(camera.matrixWorld);
    this.projection.copy(camera.projectionMatrix);
    const w = canvas.clientWidth, h = canvas.clientHeight, left = canvas.offsetLeft, top = canvas.offsetTop;
    const placed = []; // screen boxes so far: a label that would cover another moves up above it
    for (let i = 0; i < entries.length; i++) place(entries[i], camera, w, h, left, top, placed);
  }
}

function isShown(group) {
  return group.visible && group.parent !== null;
}

function place(e, camera, w, h, left, top, placed) {
  e.shown = isShown(e.group);
  e.world.copy(e.group.matrixWorld);
  _p.copy(e.anchor).applyMatrix4(e.group.matrixWorld).project(camera);
  const onScreen = e.shown && Math.abs(_p.z) < 1 && Math.abs(_p.x) <= 1 && Math.abs(_p.y) <= 1;
  e.el.hidden = !onScreen;
  if (!onScreen) return;
  const x = left + (_p.x + 1) / 2 * w;
  const bw = e.el.offsetWidth, bh = e.el.offsetHeight;
  let y = top + (1 - _p.y) / 2 * h - bh / 2;
  for (let moved = true; moved;) {
    moved = false;
    for (const b of placed) {
      if (Math.abs(x - b.x) < (bw + b.w) / 2 && y < b.y + b.h && y + bh > b.y) { y = b.y - bh - 2; moved = true; }
    }
  }
  placed.push({ x, y, w: bw, h: bh });
  e.el.style.transform = `translate(${(x - bw / 2).toFixed(1)}px, ${y.toFixed(1)}px)`;
}
