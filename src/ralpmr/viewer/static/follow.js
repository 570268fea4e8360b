// Following a case's new captures (`?follow=1`; `/cases/<case>/live` opens the newest capture so):
// the page asks the server for a newer capture — a request that waits up to 20 s for one — and opens
// it in place as soon as it is written (no reload: a VR session, the view and the MR planes stay).
// It never drops what the surgeon is doing for it: with the models grabbed or an alignment not yet
// saved, it says a new capture is there and opens it once that is over.
import { $, V, api, captureUrl, esc, hooks, route, setStatus } from './core.js';

const WAIT_S = 20;
const follow = { pending: null, opening: false, checking: null };

function captureLink(id) {
  return captureUrl(route.caseId, id) + location.search;
}

function setNote(html, kind = '') {
  const el = $('follow');
  el.innerHTML = html;
  el.className = kind;
  el.hidden = false;
}

/** The surgeon is at work on this capture: an unsaved alignment (a manual one of a failed capture included), or the models held. */
function busy() {
  return V.dirty || (V.manual && V.registration.status !== 'ok') || (V.xrState && V.xrState.grabbedBy >= 0);
}

/** Open the pending capture, in place where the page can (else by loading its page), unless busy. */
async function openWhenFree() {
  const id = follow.pending;
  if (!id || follow.opening || busy()) return;
  follow.opening = true;
  clearInterval(follow.checking);
  follow.checking = null;
  const noticedEpochMs = follow.noticedEpochMs;
  setNote(`opening capture ${esc(id)}…`, 'new');
  try {
    const swap = hooks.openCapture(id);
    if (!swap) {
      // When the page noticed it (epoch ms): the opened page keeps it as `V.followed`.
      sessionStorage.setItem('ralpmr-followed', JSON.stringify({ id, noticedEpochMs }));
      location.replace(captureLink(id));
      return;
    }
    await swap;
    V.followed = { id, noticedEpochMs, drawnEpochMs: performance.timeOrigin + performance.now() };
    follow.pending = null;
    setNote('live: new captures open here');
    setStatus(`capture ${id} opened`);
    hooks.hud(`capture ${id}: ${V.registration.status}`);
  } catch (e) {
    setStatus(`capture ${id} could not be opened in place (${e.message}): loading its page`, 'bad');
    location.replace(captureLink(id));
  } finally {
    follow.opening = false;
  }
}

function arrived(capture) {
  follow.pending = capture.id;
  follow.noticedEpochMs = Date.now();
  if (busy()) {
    const held = !V.dirty && !V.manual;
    const why = held ? 'opens when you let go of the models' : 'opens once your alignment is saved or discarded';
    setNote(`new capture <a href="${captureLink(capture.id)}">${esc(capture.id)}</a> (${esc(capture.status || '?')}) — ${why}`, 'new');
    hooks.hud(`new capture ${capture.id}: ${held ? 'let go to open it' : 'save (A) or discard first'}`);
    if (!follow.checking) follow.checking = setInterval(openWhenFree, 300);
    return Promise.resolve();
  }
  return openWhenFree();
}

async function waitForCaptures() {
  let retry = 0;
  for (;;) {
    const after = follow.pending || route.captureId || '';
    try {
      const capture = await api.json(
        `/api/cases/${encodeURIComponent(route.caseId)}/latest?wait=${WAIT_S}&after=${encodeURIComponent(after)}`);
      retry = 0;
      if (capture.id && capture.id !== after) await arrived(capture);
      else if (!follow.pending) setNote('live: new captures open here');
    } catch (e) {
      if (e.message === 'unknown case') { setNote('live: no such case', 'bad'); return; } // the page says so too
      retry = Math.min(5, retry + 1);
      setNote(`live: the viewer does not answer (${esc(e.message)}); trying again`, 'bad');
      await new Promise((resolve) => setTimeout(resolve, 1000 * retry));
    }
  }
}

/** Follow the route's case: called once, when the page has `?follow=1`. */
function startFollowing() {
  const followed = JSON.parse(sessionStorage.getItem('ralpmr-followed') || 'null');
  sessionStorage.removeItem('ralpmr-followed');
  if (followed && followed.id === route.captureId) V.followed = followed;
  setNote('live: new captures open here');
  waitForCaptures();
}

export { startFollowing };
