"""Scene (GLB) + overlay + their PNG writing for one capture, with the alternatives timed in the same run.

    python benchmarks/scene_overlay.py [--repeat 5] [--frequency 32] [--points 30000]

Workload: 8 pre-op structures as geodesic domes of the pre-op frequency (32 -> 20,480
faces each, like ``HybridModel.reconstruct``), deformed into organ-like ellipsoids, and a
stereo surface of ~30k points (image-grid triangulation, ~60k triangles) textured with a
1280x1024 endoscope-like image.  Together that is ~224k triangles, so the 125k budget
forces decimation on every capture, as in the real pipeline (the demo case: 111k pre-op
triangles + a 61k-triangle surface).

Timed (median of --repeat runs, wall and CPU):

- ``scene``: build_capture_scene + to_glb, texture = the left image's PNG file bytes;
  *before*: from the pre-op models (decimated per capture), *after*: from the display
  meshes pre-op stores once (``prepare_display_meshes``, timed on its own);
- ``overlay``: render_overlay (prostate, tumour, NVBs, urethra outlines);
- ``write``: the two PNG encodes of a capture (overlay.png, error_histogram.png):
  the overlay at OpenCV's default (level 3) and at ours (level 1, Huffman-only, Up filter),
  with file sizes; the histogram drawn by OpenCV and by matplotlib (warm);
- the texture as PNG file bytes (passed through), or encoded from an array as PNG / JPEG 90.

Baselines, same data, same run: trimesh's GLB export of the same meshes (no budget, no
texture), and overlay silhouettes rasterised with one ``cv2.fillConvexPoly`` per triangle.

Target (issue 13): scene + overlay + write <= 0.1 s on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from ralpmr.projection import project_points  # noqa: E402
from ralpmr.scene.display import prepare_display_meshes  # noqa: E402
from ralpmr.scene.images import encode_png  # noqa: E402
from ralpmr.scene.overlay import render_overlay  # noqa: E402
from ralpmr.scene.plots import error_histogram_png  # noqa: E402
from ralpmr.scene.rules import build_capture_scene  # noqa: E402
from ralpmr.shape.icosphere import geodesic_dome  # noqa: E402
from ralpmr.transforms import R_LPS_TO_CAMERA_PRIOR, apply_transform, make_transform  # noqa: E402

W, H = 1280, 1024
K = np.array([[1100.0, 0, 640], [0, 1100.0, 512], [0, 0, 1]])
DIST = np.array([-0.15, 0.03, 0.0005, -0.0004, 0.0])

ORGANS = {  # centre (LPS mm), semi-axes (mm)
    "prostate": ((0, 0, 0), (22, 17, 20)),
    "tumor_1": ((6, 5, -4), (5, 4, 4)),
    "urethra": ((0, 0, 0), (3, 3, 30)),
    "nvb_left": ((18, 12, 0), (2.5, 2.5, 25)),
    "nvb_right": ((-18, 12, 0), (2.5, 2.5, 25)),
    "bladder": ((0, -5, 40), (35, 30, 25)),
    "seminal_vesicles": ((0, 18, 25), (25, 8, 6)),
    "rectum": ((0, 35, 0), (16, 14, 45)),
}


def organ_meshes(frequency: int) -> dict:
    v, f = geodesic_dome(frequency)
    return {k: (v * np.asarray(ax) + np.asarray(c), f.copy()) for k, (c, ax) in ORGANS.items()}


def endoscope_image() -> np.ndarray:
    """A smooth, tissue-like 1280x1024 RGB image (compresses like a real frame, unlike noise)."""
    shared = Path(os.environ.get("RALPMR_SHARED_DATA", REPO.parent / "shared" / "data"))
    real = shared / "hamlyn-stereo-heart-phantom" / "f7_dynamic_deint_L_0100.png"
    print(f"texture: {real if real.exists() else 'synthetic (no ' + str(real) + ')'}")  # the PNG sizes depend on it
    if real.exists():
        return cv2.cvtColor(cv2.resize(cv2.imread(str(real)), (W, H), interpolation=cv2.INTER_CUBIC), cv2.COLOR_BGR2RGB)
    rng = np.random.default_rng(0)
    small = rng.integers(60, 200, (32, 40, 3)).astype(np.uint8)
    return cv2.GaussianBlur(cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC), (0, 0), 3)


def stereo_surface(n_points: int, z0: float = 85.0):
    nx = int(round(np.sqrt(n_points * W / H)))
    ny = int(round(n_points / nx))
    xs = (np.arange(nx) + 0.5) * W / nx
    ys = (np.arange(ny) + 0.5) * H / ny
    X, Y = np.meshgrid(xs, ys)
    Z = z0 + 6 * np.sin(X / 90) * np.cos(Y / 70)
    V = np.stack([(X - K[0, 2]) * Z / K[0, 0], (Y - K[1, 2]) * Z / K[1, 1], Z], -1).reshape(-1, 3)
    uv = np.stack([(X + 0.5) / W, (Y + 0.5) / H], -1).reshape(-1, 2)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    return V, F, uv


def fillpoly_outlines(img, meshes_cam) -> np.ndarray:
    """Baseline overlay: per-triangle cv2.fillConvexPoly, then findContours/drawContours."""
    out = img.copy()
    for V, F in meshes_cam.values():
        uv = project_points(V, K, DIST)
        ok = np.isfinite(uv[:, 0])
        tri = uv[F[ok[F].all(axis=1)]]
        mask = np.zeros((H, W), np.uint8)
        for t in np.round(tri * 8).astype(np.int32):
            cv2.fillConvexPoly(mask, t, 255, cv2.LINE_8, 3)
        cs, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, cs, -1, (255, 200, 80), 2, cv2.LINE_AA)
    return out


CPU_TIMES: dict[int, float] = {}


def median_time(fn, repeat: int) -> float:
    """Median wall seconds of *fn*; its median CPU seconds go to ``CPU_TIMES[id(result)]``.

    CPU time is reported too because this machine is shared: under load the
    wall time of a single-threaded step can be several times its CPU time.
    """
    times, cpu = [], []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    wall = statistics.median(times)
    CPU_TIMES[id(wall)] = statistics.median(cpu)
    return wall


def ms(t: float) -> str:
    return f"{t * 1e3:7.1f} ms wall, {CPU_TIMES.get(id(t), float('nan')) * 1e3:6.1f} ms CPU"


def cpu(t: float) -> float:
    return CPU_TIMES[id(t)]


def opencv_default_png(rgb) -> bytes:
    """OpenCV's default PNG (zlib level 3, default strategy, adaptive filters): the 'before' of the overlay."""
    return cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


def opencv_jpeg(rgb, quality: int = 90) -> bytes:
    """The texture as JPEG: the smaller, lossy alternative to embedding the PNG."""
    return cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def matplotlib_histogram(dists) -> bytes:
    """Baseline: the histogram the way the report drew it before, with matplotlib (Agg)."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.2, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    counts, edges = np.histogram(dists[dists <= 3.0], bins=np.linspace(0, 3.0, 61))
    ax.stairs(counts, edges, fill=True, color="#4c72b0", edgecolor="white", linewidth=0.4)
    for v, c, ls in ((dists.mean(), "#c44e52", "-"), (np.median(dists), "#dd8452", "--")):
        ax.axvline(v, color=c, linestyle=ls, linewidth=2, label=f"{v:.2f} mm")
    ax.legend(fontsize=9, loc="upper right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def workload(args):
    organs = organ_meshes(args.frequency)
    V, F, uv = stereo_surface(args.points)
    image = endoscope_image()
    T = make_transform(R_LPS_TO_CAMERA_PRIOR, [0.0, 0.0, 110.0])
    outlined = {k: v for k, v in organs.items() if k in ("prostate", "tumor_1", "nvb_left", "nvb_right", "urethra")}
    meshes_cam = {k: (apply_transform(T, v), f) for k, (v, f) in outlined.items()}
    return organs, (V, F, uv), image, T, meshes_cam


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--frequency", type=int, default=32, help="pre-op dome frequency (faces = 20 f^2)")
    ap.add_argument("--points", type=int, default=30_000, help="stereo surface points")
    args = ap.parse_args()
    import trimesh  # baseline only

    organs, (V, F, uv), image, T, meshes_cam = workload(args)
    png_bytes = encode_png(image)
    extras = {"case_id": "bench", "capture_id": "bench"}
    n_tri = sum(len(f) for _, f in organs.values()) + len(F)
    print(
        f"workload: 8 structures x {len(organs['prostate'][1])} faces + surface {len(V)} points / "
        f"{len(F)} triangles = {n_tri} triangles; texture {W}x{H}"
    )
    display = prepare_display_meshes(organs)
    scenes = {}

    def scene(models, texture=png_bytes):
        sb = build_capture_scene(models, T, (V, F, uv, texture), extras, camera_matrix=K)
        scenes["glb"] = sb.to_glb()
        scenes["summary"] = sb.last_summary

    overlay = render_overlay(image, meshes_cam, K, DIST)
    dists = np.abs(np.random.default_rng(0).normal(0, 1.4, 20_000))
    scene(display)
    matplotlib_histogram(dists)  # matplotlib's first figure (~1 s) is not what a warm server pays
    r = args.repeat
    t = {
        "prepare": median_time(lambda: prepare_display_meshes(organs), r),
        "scene_models": median_time(lambda: scene(organs), r),
        "scene_display": median_time(lambda: scene(display), r),
        "overlay": median_time(lambda: render_overlay(image, meshes_cam, K, DIST), r),
        "png_default": median_time(lambda: opencv_default_png(overlay), r),
        "png_ours": median_time(lambda: encode_png(overlay), r),
        "hist_opencv": median_time(lambda: error_histogram_png(dists), r),
        "hist_mpl": median_time(lambda: matplotlib_histogram(dists), r),
        "tex_png": median_time(lambda: encode_png(image), r),
        "tex_jpeg": median_time(lambda: opencv_jpeg(image), r),
    }
    sizes = {
        "png_default": len(opencv_default_png(overlay)),
        "png_ours": len(encode_png(overlay)),
        "tex_png": len(png_bytes),
        "tex_jpeg": len(opencv_jpeg(image)),
    }
    scene(display)
    summary = scenes["summary"]

    def trimesh_baseline():
        sc = trimesh.Scene()
        for k, (v, f) in organs.items():
            sc.add_geometry(trimesh.Trimesh(v, f, process=False), node_name=k)
        sc.add_geometry(trimesh.Trimesh(V, F, process=False), node_name="stereo_surface")
        return sc.export(file_type="glb")

    trimesh_baseline()
    t["trimesh"] = median_time(trimesh_baseline, r)
    t["fillpoly"] = median_time(lambda: fillpoly_outlines(image, meshes_cam), max(1, r // 2))
    report(t, sizes, summary)


def report(t: dict, sizes: dict, summary) -> None:
    import os

    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"scene.glb: {summary.describe()}")
    print(f"pre-op display meshes (once per case, at pre-op): {ms(t['prepare'])}")
    print(f"scene before, from the models (decimated per capture): {ms(t['scene_models'])}")
    print(
        f"scene after, from the stored display meshes        : {ms(t['scene_display'])}"
        f"  -> {cpu(t['scene_display']) / cpu(t['scene_models']):.2f} of before (CPU)"
    )
    print(f"overlay render                                     : {ms(t['overlay'])}")
    print(
        f"overlay.png before, OpenCV default (level 3)       : {ms(t['png_default'])}, "
        f"{sizes['png_default'] / 1e6:.2f} MB"
    )
    print(f"overlay.png after, level 1 Huffman-only, Up filter : {ms(t['png_ours'])}, {sizes['png_ours'] / 1e6:.2f} MB")
    print(f"error_histogram.png (OpenCV)                       : {ms(t['hist_opencv'])}")
    print(
        f"baseline: the same with matplotlib (warm)          : {ms(t['hist_mpl'])}"
        f"  -> {cpu(t['hist_mpl']) / cpu(t['hist_opencv']):.1f}x OpenCV's CPU"
    )
    print(
        f"texture: PNG file bytes passed through (0 ms); from an array: PNG {ms(t['tex_png'])}, "
        f"{sizes['tex_png'] / 1e6:.2f} MB; JPEG 90 {ms(t['tex_jpeg'])}, {sizes['tex_jpeg'] / 1e6:.2f} MB"
    )
    after = cpu(t["scene_display"]) + cpu(t["overlay"]) + cpu(t["png_ours"]) + cpu(t["hist_opencv"])
    before = cpu(t["scene_models"]) + cpu(t["overlay"]) + cpu(t["png_default"]) + cpu(t["hist_opencv"])
    wall = t["scene_display"] + t["overlay"] + t["png_ours"] + t["hist_opencv"]
    print(
        f"scene + overlay + write (two PNGs), after : {wall * 1e3:7.1f} ms wall, {after * 1e3:6.1f} ms CPU "
        f"(before: {before * 1e3:6.1f} ms CPU; target <= 100 ms)"
    )
    print(
        f"baseline trimesh GLB export (no budget, no texture): {ms(t['trimesh'])} "
        f"-> ralpmr scene / trimesh = {cpu(t['scene_display']) / cpu(t['trimesh']):.2f} CPU"
    )
    print(
        f"baseline per-triangle fillConvexPoly overlay render: {ms(t['fillpoly'])} "
        f"-> ralpmr render / baseline = {cpu(t['overlay']) / cpu(t['fillpoly']):.2f} CPU"
    )


if __name__ == "__main__":
    main()
