"""Scene (GLB) + overlay writing time for one capture, beside simple baselines in the same run.

    python benchmarks/scene_overlay.py [--repeat 5] [--frequency 32] [--points 30000]

Workload: 8 pre-op structures as geodesic domes of the pre-op frequency (32 -> 20,480
faces each, like ``HybridModel.reconstruct``), deformed into organ-like ellipsoids, and a
stereo surface of ~30k points (image-grid triangulation, ~60k triangles) textured with a
1280x1024 endoscope-like image.  Together that is ~224k triangles, so the 125k budget
forces decimation on every capture, as in the real pipeline.

Timed (median of --repeat runs):

- ``scene``: build_capture_scene + to_glb (decimation, PNG texture) + atomic write;
  once with the texture as an RGB array (PNG encoded here) and once with the PNG file
  bytes passed through (what a capture that already saved ``left.png`` can do);
- ``overlay``: render_overlay (prostate, tumour, NVBs, urethra outlines) + write_png.

Baselines, same data, same run:

- trimesh's GLB export of the same meshes (no budget, no texture);
- overlay silhouettes rasterised with one ``cv2.fillConvexPoly`` call per triangle
  (compared with ``render_overlay`` alone, without the PNG writing).

Target (issue 6): scene + overlay <= ~0.2 s of the 1.5 s capture budget on 2 cores.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from ralpmr.scene import gltf as gltf_module  # noqa: E402
from ralpmr.scene import overlay as overlay_module  # noqa: E402
from ralpmr.scene.gltf import build_capture_scene  # noqa: E402
from ralpmr.scene.overlay import encode_png, project_points, render_overlay, write_png  # noqa: E402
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
    real = REPO.parent / "shared" / "data" / "hamlyn-stereo-heart-phantom" / "f7_dynamic_deint_L_0100.png"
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


def cold() -> None:
    """Forget cached decimations/edge topologies: a capture process starts without them."""
    gltf_module._DECIMATE_CACHE.clear()
    overlay_module._TOPOLOGY_CACHE.clear()


def median_time(fn, repeat: int, *, warm: bool = False) -> float:
    """Median wall seconds of *fn*; its median CPU seconds go to ``CPU_TIMES[id(result)]``.

    CPU time is reported too because this machine is shared: under load the
    wall time of a single-threaded step can be several times its CPU time.
    """
    times, cpu = [], []
    for _ in range(repeat):
        if not warm:
            cold()
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    wall = statistics.median(times)
    CPU_TIMES[id(wall)] = statistics.median(cpu)
    return wall


def ms(t: float) -> str:
    return f"{t * 1e3:7.1f} ms wall, {CPU_TIMES.get(id(t), float('nan')) * 1e3:6.1f} ms CPU"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--frequency", type=int, default=32, help="pre-op dome frequency (faces = 20 f^2)")
    ap.add_argument("--points", type=int, default=30_000, help="stereo surface points")
    args = ap.parse_args()

    import trimesh  # baseline only

    organs = organ_meshes(args.frequency)
    V, F, uv = stereo_surface(args.points)
    image = endoscope_image()
    png_bytes = encode_png(image)
    T = make_transform(R_LPS_TO_CAMERA_PRIOR, [0.0, 0.0, 110.0])
    extras = {"case_id": "bench", "capture_id": "bench"}
    n_tri = sum(len(f) for _, f in organs.values()) + len(F)
    print(f"workload: 8 structures x {len(next(iter(organs.values()))[1])} faces + surface {len(V)} points / "
          f"{len(F)} triangles = {n_tri} triangles; texture {W}x{H}")

    outlined = {k: v for k, v in organs.items() if k in ("prostate", "tumor_1", "nvb_left", "nvb_right", "urethra")}
    meshes_cam = {k: (apply_transform(T, v), f) for k, (v, f) in outlined.items()}

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        summary = {}

        def scene(texture):
            sb = build_capture_scene(organs, T, (V, F, uv, texture), extras, camera_matrix=K)
            summary["s"] = sb.write_glb(tmp / "scene.glb")

        def overlay():
            write_png(tmp / "overlay.png", render_overlay(image, meshes_cam, K, DIST))

        def trimesh_baseline():
            sc = trimesh.Scene()
            for k, (v, f) in organs.items():
                sc.add_geometry(trimesh.Trimesh(v, f, process=False), node_name=k)
            sc.add_geometry(trimesh.Trimesh(V, F, process=False), node_name="stereo_surface")
            (tmp / "trimesh.glb").write_bytes(sc.export(file_type="glb"))

        def overlay_baseline():
            fillpoly_outlines(image, meshes_cam)

        scene(png_bytes)  # warm-up (imports, caches)
        overlay()
        t_scene_array = median_time(lambda: scene(image), args.repeat)
        t_scene_bytes = median_time(lambda: scene(png_bytes), args.repeat)
        t_overlay = median_time(overlay, args.repeat)
        t_warm = median_time(lambda: (scene(png_bytes), overlay()), args.repeat, warm=True)
        trimesh_baseline()
        t_trimesh = median_time(trimesh_baseline, args.repeat)
        t_fill = median_time(overlay_baseline, max(1, args.repeat // 2))
        t_overlay_only = median_time(lambda: render_overlay(image, meshes_cam, K, DIST), args.repeat)
        from ralpmr.scene.plots import error_histogram_png

        dists = np.abs(np.random.default_rng(0).normal(0, 1.4, 20_000))
        t_hist = median_time(lambda: error_histogram_png(dists, renderer="opencv"), args.repeat)
        s = summary["s"]

    import os

    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"scene.glb: {s.describe()}")
    print(f"scene (texture as RGB array -> PNG) : {ms(t_scene_array)}")
    print(f"scene (texture as PNG file bytes)   : {ms(t_scene_bytes)}")
    print(f"overlay (render + write_png)        : {ms(t_overlay)}")
    print(f"overlay render only                 : {ms(t_overlay_only)}")
    cpu = CPU_TIMES[id(t_scene_bytes)] + CPU_TIMES[id(t_overlay)]
    print(f"scene (PNG bytes) + overlay         : {(t_scene_bytes + t_overlay) * 1e3:7.1f} ms wall, "
          f"{cpu * 1e3:6.1f} ms CPU (target <= ~200 ms)")
    print(f"error histogram, renderer='opencv'  : {ms(t_hist)}")
    print(f"same, pre-op decimation/topology cached (nudge, reprocess): {ms(t_warm)}")
    print(f"baseline trimesh GLB export (no budget, no texture): {ms(t_trimesh)} "
          f"-> ralpmr scene (bytes) / trimesh = {t_scene_bytes / t_trimesh:.2f} wall, "
          f"{CPU_TIMES[id(t_scene_bytes)] / CPU_TIMES[id(t_trimesh)]:.2f} CPU")
    print(f"baseline per-triangle fillConvexPoly overlay render: {ms(t_fill)} "
          f"-> ralpmr render / baseline = {t_overlay_only / t_fill:.2f} wall, "
          f"{CPU_TIMES[id(t_overlay_only)] / CPU_TIMES[id(t_fill)]:.2f} CPU")

if __name__ == "__main__":
    main()
