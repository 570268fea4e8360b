"""The frame-rate half of ``benchmarks/viewer.py``: one page per burst, viewer and plain page in
adjacent pairs, ratios per pair, medians over cycles; allocations per frame by script.

Why pairs: on a shared machine the plain page alone moved by 3x between cycles (280-794 fps), so a
page is compared with a plain-page burst measured just before or just after it (the order
alternates), never with one from another part of the run.
"""

from __future__ import annotations

import os
import statistics
from typing import Any
from urllib.parse import urlparse

import numpy as np

#: print every burst as it ends (benchmarks/viewer.py -v)
VERBOSE = False

MEASURE_JS = """async (n) => {
  const t = [];
  await new Promise((done) => {
    const step = (ts) => { t.push(ts); if (t.length <= n) requestAnimationFrame(step); else done(); };
    requestAnimationFrame(step);
  });
  const dt = []; for (let i = 1; i < t.length; i++) dt.push(t[i] - t[i - 1]);
  return dt;
}"""


class Bench:
    """One benchmarked page: how to open it, start/stop its loop and count its frames."""

    def __init__(self, name: str, url: str, ready: str, obj: str):
        self.name, self.url, self.ready, self.obj = name, url, ready, obj
        self.page: Any = None
        self.first_frames_ms: list[float] = []
        self.rounds: list[dict] = []
        #: per pair: (this page's fps / the plain page's, the plain page's CPU per frame / this page's)
        self.pairs: list[tuple[float, float]] = []
        self.alloc: dict[str, float] = {}

    def open(self, browser):
        self.page = browser.new_page(viewport={"width": 1400, "height": 860})
        self.page.set_default_timeout(300_000)
        self.page.goto(self.url, wait_until="commit")  # ready is the page's own flag, after its first frame
        self.page.wait_for_function(self.ready, polling=200)
        self.first_frames_ms.append(self.page.evaluate(f"{self.obj}.firstFrameMs"))
        self.loop(False)

    def loop(self, on: bool):
        if on:  # only the front tab is visible, and a hidden tab gets (almost) no animation frames
            self.page.bring_to_front()
        self.page.evaluate(f"{self.obj}.setLoop({'true' if on else 'false'})")

    def frames(self) -> int:
        return self.page.evaluate(f"{self.obj}.frames")


def browser_cpu_seconds() -> float:
    """CPU time used so far by this process's children (the browser: its GPU process runs SwiftShader)."""
    import psutil

    total = 0.0
    for child in psutil.Process().children(recursive=True):
        try:
            t = child.cpu_times()
        except psutil.Error:  # a process that just ended
            continue
        total += t.user + t.system
    return total


def stats(dt: list[float], cpu_s: float) -> dict:
    a = np.asarray(dt)
    return {
        "fps": 1000.0 / float(a.mean()),
        "p50_ms": float(np.percentile(a, 50)),
        "p95_ms": float(np.percentile(a, 95)),
        # CPU per frame counts the work, not the waiting: meant to move less with other load on the machine.
        "cpu_ms": 1000.0 * cpu_s / len(dt),
    }


def burst(browser, b: Bench, frames: int, warmup: int) -> dict:
    """Open *b*, run its loop for *warmup* frames unmeasured, then *frames* measured ones; close it."""
    b.open(browser)
    b.loop(True)
    b.page.evaluate(MEASURE_JS, warmup)
    c0 = browser_cpu_seconds()
    dt = b.page.evaluate(MEASURE_JS, frames)
    r = stats(dt, browser_cpu_seconds() - c0)
    r["load"] = os.getloadavg()[0]
    b.page.close()
    b.rounds.append(r)
    if VERBOSE:
        print(f"    {b.name}: {r['fps']:.1f} fps, {r['cpu_ms']:.1f} ms CPU per frame, load {r['load']:.1f}", flush=True)
    return r


def measure_frame_rates(browser, benches: list[Bench], rounds: int, frames: int, warmup: int) -> None:
    """*rounds* cycles; in each, every page but the plain one is measured beside a plain-page burst
    (plain first in even pairs, second in odd ones), pages in an order rotated per cycle."""
    plain, others = benches[0], benches[1:]
    for c in range(rounds):
        order = others[c % len(others) :] + others[: c % len(others)]
        line = []
        for k, b in enumerate(order):
            first, second = (plain, b) if (c + k) % 2 == 0 else (b, plain)
            burst(browser, first, frames, warmup)
            burst(browser, second, frames, warmup)
            x, p = b.rounds[-1], plain.rounds[-1]
            b.pairs.append((x["fps"] / p["fps"], p["cpu_ms"] / x["cpu_ms"]))
            line.append(
                f"{b.name} {x['fps']:.0f} / plain {p['fps']:.0f} fps = {b.pairs[-1][0]:.2f} (CPU {b.pairs[-1][1]:.2f})"
            )
        print(f"  cycle {c + 1} (load {os.getloadavg()[0]:.1f}): " + "; ".join(line), flush=True)


def ratio(b: Bench, key: str) -> tuple[float, float, float]:
    """Median and quartiles over *b*'s pairs of its frame rate over the plain page's ("fps") or of the
    plain page's CPU time per frame over *b*'s ("cpu"); the plain page itself: 1."""
    if not b.pairs:
        return 1.0, 1.0, 1.0
    r = [pair[0 if key == "fps" else 1] for pair in b.pairs]
    q1, q3 = np.percentile(r, [25, 75])
    return statistics.median(r), float(q1), float(q3)


def report(benches: list[Bench], triangles: int, w: int, h: int, args) -> None:
    med = statistics.median
    loads = [r["load"] for b in benches for r in b.rounds]
    print(
        f"viewer benchmark: capture scene of {triangles} triangles, canvas {w}x{h}, "
        f"{'GPU' if args.gpu else 'SwiftShader (software GL)'}, {args.frames} frames (after {args.warmup} warm-up) "
        f"x {args.rounds} cycles, {os.cpu_count()} CPUs, load average {min(loads):.1f}-{max(loads):.1f}"
    )
    print(
        f"{'page':16s} {'fps':>6s} {'p50 ms':>6s} {'p95 ms':>6s} {'fps ratio (IQR)':>22s} "
        f"{'CPU ms/frame':>12s} {'CPU ratio (IQR)':>22s} {'first frame ms':>14s}"
    )
    for b in benches:
        f, f1, f3 = ratio(b, "fps")
        c, c1, c3 = ratio(b, "cpu")
        print(
            f"{b.name:16s} {med(r['fps'] for r in b.rounds):6.1f} {med(r['p50_ms'] for r in b.rounds):6.1f} "
            f"{med(r['p95_ms'] for r in b.rounds):6.1f} {f:8.3f} {f'({f1:.3f}-{f3:.3f})':>13s} "
            f"{med(r['cpu_ms'] for r in b.rounds):12.2f} {c:8.3f} {f'({c1:.3f}-{c3:.3f})':>13s} "
            f"{med(b.first_frames_ms):14.0f}"
        )
    f, _, _ = ratio(benches[1], "fps")
    c, _, _ = ratio(benches[1], "cpu")
    print(
        f"frame-rate ratio viewer / plain (median of {len(benches[1].pairs)} adjacent pairs): {f:.3f} by frame "
        f"times, {c:.3f} by CPU time per frame; target >= 0.9: {'met' if min(f, c) >= 0.9 else 'NOT met'}"
    )


def script_of(url: str) -> str:
    """A short name for the script a call frame belongs to."""
    if not url:
        return "(no script)"
    path = urlparse(url).path
    if path.startswith("/vendor/three/examples/jsm/"):
        return "three addon " + path.rsplit("/", 1)[-1]
    if path.startswith("/vendor/three/build/"):
        return "three " + path.rsplit("/", 1)[-1]
    return path.rsplit("/", 1)[-1] or path


def allocations_per_frame(bench: Bench, frames: int) -> dict[str, float]:
    """Bytes allocated per frame by each script (V8 sampling heap profiler, collected objects included)."""
    cdp = bench.page.context.new_cdp_session(bench.page)
    cdp.send("HeapProfiler.enable")
    bench.loop(True)
    bench.page.wait_for_timeout(300)
    f0 = bench.frames()
    cdp.send(
        "HeapProfiler.startSampling",
        {"samplingInterval": 64, "includeObjectsCollectedByMinorGC": True, "includeObjectsCollectedByMajorGC": True},
    )
    bench.page.wait_for_function(f"{bench.obj}.frames >= {f0 + frames}", polling=250)
    profile = cdp.send("HeapProfiler.stopSampling")["profile"]
    n = bench.frames() - f0
    bench.loop(False)
    cdp.detach()
    out: dict[str, float] = {}

    def walk(node, owner):
        url = node["callFrame"].get("url", "")
        owner = script_of(url) if url else owner
        if node["selfSize"]:
            out[owner] = out.get(owner, 0.0) + node["selfSize"]
        for child in node.get("children", []):
            walk(child, owner)

    walk(profile["head"], "(no script)")
    return {k: v / n for k, v in sorted(out.items(), key=lambda kv: -kv[1])}


def print_allocations(b: Bench) -> None:
    parts = ", ".join(f"{k} {v:.0f}" for k, v in b.alloc.items() if v >= 1) or "none"
    print(f"allocated per frame, {b.name}: {sum(b.alloc.values()):.0f} B ({parts})", flush=True)
