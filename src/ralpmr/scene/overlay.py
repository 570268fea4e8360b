"""2-D overlay: the outer contours of the projected organ meshes on the left endoscope image (``docs/scene.md``).

Camera frame: OpenCV left camera (x right, y down, z forward, mm); images are RGB ``uint8``.
"""

from __future__ import annotations

from concurrent.futures import Executor

import numpy as np

from ..organs import is_tumor, organ_color, organ_display_name
from ..projection import project_points
from .images import as_rgb_image

__all__ = [
    "OUTLINED_STRUCTURES",
    "edge_topology",
    "silhouette_mask",
    "silhouette_contours",
    "render_overlay",
]

#: Structures outlined on the overlay (plus every ``tumor_*``), in drawing order.
OUTLINED_STRUCTURES = ("prostate", "urethra", "nvb_left", "nvb_right")

#: Canvas margin (px) around the image so outlines leaving the image don't run along its edge.
_MARGIN = 4
_SHIFT = 3  # sub-pixel bits for cv2 drawing


def _projected_mesh(vertices_cam, faces, K, dist) -> tuple[np.ndarray, np.ndarray]:
    """Canvas pixel coordinates of the vertices and the faces whose vertices all project."""
    V = np.asarray(vertices_cam, dtype=float).reshape(-1, 3)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(F) == 0 or len(V) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3), np.int64)
    P = project_points(V, K, dist) + _MARGIN
    good = np.isfinite(P[:, 0])
    if not good.all():
        F = F[good[F[:, 0]] & good[F[:, 1]] & good[F[:, 2]]]
        P = np.nan_to_num(P)
    # Keep coordinates well inside int32 after the sub-pixel shift.
    return np.clip(P, -1e5, 1e5), F


def edge_topology(F: np.ndarray) -> tuple[np.ndarray, ...]:
    """Edges of a face array, split into manifold pairs and the rest.

    Returns ``(a, b, o1, o2, other)``: for each edge shared by exactly two faces
    its endpoints *a*, *b* and the two opposite vertices *o1*, *o2*; and
    ``other`` ``(K, 2)``, the boundary and non-manifold edges.
    """
    F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    f0, f1, f2 = F[:, 0], F[:, 1], F[:, 2]
    a = np.concatenate([f0, f1, f2])
    b = np.concatenate([f1, f2, f0])
    o = np.concatenate([f2, f0, f1])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    m = len(a)
    n = int(hi.max()) + 1 if m else 1
    ekey = lo * n + hi
    if n * n * max(m, 1) < (1 << 62):
        packed = np.sort(ekey * m + np.arange(m))
        order, ks = packed % m, packed // m
    else:  # pragma: no cover - meshes with millions of vertices
        order = np.argsort(ekey, kind="stable")
        ks = ekey[order]
    starts = np.flatnonzero(np.concatenate([[True], ks[1:] != ks[:-1]])) if m else np.zeros(0, np.int64)
    counts = np.diff(np.append(starts, m))
    pair = starts[counts == 2]
    e1, e2 = order[pair], order[pair + 1]
    single = order[starts[counts != 2]]
    return (lo[e1], hi[e1], o[e1], o[e2], np.stack([lo[single], hi[single]], axis=1))


def _outline_edges(P: np.ndarray, F: np.ndarray, topology=None) -> np.ndarray:
    """Edges ``(E, 2)`` that can lie on the projected silhouette: folds, boundary and non-manifold edges.

    The fold test does not depend on the winding; an extra edge is harmless (it lies inside).
    """
    a, b, o1, o2, other = edge_topology(F) if topology is None else topology
    x, y = np.ascontiguousarray(P[:, 0]), np.ascontiguousarray(P[:, 1])  # 1-D gathers: ~3x faster than rows
    ax, ay = x.take(a), y.take(a)
    dx, dy = x.take(b) - ax, y.take(b) - ay
    side1 = dx * (y.take(o1) - ay) - dy * (x.take(o1) - ax)
    side2 = dx * (y.take(o2) - ay) - dy * (x.take(o2) - ax)
    fold = np.flatnonzero(side1 * side2 >= 0)
    return np.concatenate([np.stack([a[fold], b[fold]], axis=1), other])


def _union_mask(
    P: np.ndarray, F: np.ndarray, canvas_hw: tuple[int, int], topology=None
) -> tuple[np.ndarray, tuple[int, int]]:
    """``(mask, (x0, y0))``: the union of the projected faces (uint8, 255 inside) in their bounding box on the canvas.

    Working on the box only keeps small structures cheap.
    """
    import cv2

    ch, cw = canvas_hw
    nothing = np.zeros((0, 0), np.uint8), (0, 0)
    if len(F) == 0:
        return nothing
    used = np.zeros(len(P), dtype=bool)
    used[F.reshape(-1)] = True
    xs, ys = P[used, 0], P[used, 1]  # per column: reductions along axis 0 of (N, 2) are slow
    bx0, by0 = int(np.floor(xs.min())) - 2, int(np.floor(ys.min())) - 2
    bx1, by1 = int(np.ceil(xs.max())) + 3, int(np.ceil(ys.max())) + 3
    x0, y0, x1, y1 = max(0, bx0), max(0, by0), min(cw, bx1), min(ch, by1)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return nothing
    rh, rw = y1 - y0, x1 - x0
    canvas = np.zeros((rh, rw), np.uint8)
    scale = 1 << _SHIFT
    offset = np.array([x0, y0], float)
    E = _outline_edges(P, F, topology)
    segs = np.round((P[E] - offset) * scale).astype(np.int32)  # (E, 2, 2)
    cv2.polylines(canvas, list(segs), False, 255, 1, cv2.LINE_8, _SHIFT)
    if (x0, y0, x1, y1) != (bx0, by0, bx1, by1):
        # The mesh leaves the canvas: faces cut by the box edge would let the flood in.
        tri = P[F]
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]  # element-wise: much faster than a reduction over axis 1
        lo, hi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
        at_border = (
            (hi[:, 0] >= x0)
            & (lo[:, 0] <= x1 - 1)
            & (hi[:, 1] >= y0)
            & (lo[:, 1] <= y1 - 1)
            & ((lo[:, 0] - x0 <= 1) | (lo[:, 1] - y0 <= 1) | (hi[:, 0] - x0 >= rw - 2) | (hi[:, 1] - y0 >= rh - 2))
        )
        for p in np.round((tri[at_border] - offset) * scale).astype(np.int32):
            cv2.fillConvexPoly(canvas, p, 255, cv2.LINE_8, _SHIFT)
    # The outermost ring is "outside" by definition: it connects every gap on the border.
    canvas[0, :] = canvas[-1, :] = 0
    canvas[:, 0] = canvas[:, -1] = 0
    cv2.floodFill(canvas, None, (0, 0), 128, flags=4)
    return np.asarray(cv2.compare(canvas, 128, cv2.CMP_NE)), (x0, y0)  # type: ignore[call-overload]


def silhouette_mask(vertices_cam, faces, K, dist, image_size) -> np.ndarray:
    """Boolean ``(H, W)`` mask of the pixels the projected mesh covers.

    Parameters
    ----------
    vertices_cam : (N, 3) array
        Mesh vertices in the camera frame (mm).
    faces : (M, 3) integer array
    K, dist
        Camera matrix and OpenCV distortion coefficients.
    image_size : (width, height)

    Notes
    -----
    Triangles with a vertex that can't be projected (see :func:`project_points`)
    are left out.  Holes in the silhouette (e.g. a tube seen end-on) are filled.
    """
    w, h = int(image_size[0]), int(image_size[1])
    P, F = _projected_mesh(vertices_cam, faces, K, dist)
    roi, (x0, y0) = _union_mask(P, F, (h + 2 * _MARGIN, w + 2 * _MARGIN))
    full = np.zeros((h + 2 * _MARGIN, w + 2 * _MARGIN), bool)
    full[y0 : y0 + roi.shape[0], x0 : x0 + roi.shape[1]] = roi > 0
    return full[_MARGIN : _MARGIN + h, _MARGIN : _MARGIN + w]


def silhouette_contours(vertices_cam, faces, K, dist, image_size, topology=None) -> list[np.ndarray]:
    """Outer contours of the projected mesh as ``(P, 2)`` int pixel arrays.

    Contours may run slightly outside the image (by up to a few pixels) where
    the structure leaves the field of view, so they are never drawn along the
    image edge.  *topology* is :func:`edge_topology` of *faces*, when known (used while
    every face projects).
    """
    import cv2

    w, h = int(image_size[0]), int(image_size[1])
    P, F = _projected_mesh(vertices_cam, faces, K, dist)
    if topology is not None and len(F) != len(np.asarray(faces).reshape(-1, 3)):
        topology = None  # faces behind the camera were dropped
    roi, (x0, y0) = _union_mask(P, F, (h + 2 * _MARGIN, w + 2 * _MARGIN), topology)
    if roi.size == 0 or not roi.any():
        return []
    contours, _ = cv2.findContours(roi, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [c.reshape(-1, 2) + (x0 - _MARGIN, y0 - _MARGIN) for c in contours]


def _silhouettes(meshes: dict, K, dist, image_size, topology: dict, pool: Executor | None) -> dict:
    """``name -> silhouette_contours(...)``; with a *pool*, about half the faces' worth is done there."""

    def contours(names: list[str]) -> dict[str, list[np.ndarray]]:
        out = {}
        for k in names:
            V, F = meshes[k]
            out[k] = silhouette_contours(V, F, K, dist, image_size, topology.get(k))
        return out

    here: list[str] = []
    there: list[str] = []
    load = [0, 0]
    for name in sorted(meshes, key=lambda k: -len(meshes[k][1])):
        side = 0 if pool is None or load[0] <= load[1] else 1
        (here, there)[side].append(name)
        load[side] += len(meshes[name][1])
    future = pool.submit(contours, there) if pool is not None and there else None  # one task: one more thread
    return {**contours(here), **(future.result() if future is not None else {})}


def _draw_legend(img: np.ndarray, entries: list[tuple[str, tuple[int, int, int]]]) -> None:
    import cv2

    h, w = img.shape[:2]
    scale = max(0.4, min(1.0, h / 1500))
    thick = max(1, int(round(scale * 2)))
    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), base = cv2.getTextSize("Ag", font, scale, thick)
    line = th + base + int(8 * scale)
    sw = int(28 * scale)  # swatch width
    pad = int(10 * scale) + 2
    width = pad * 3 + sw + max(cv2.getTextSize(t, font, scale, thick)[0][0] for t, _ in entries)
    height = pad * 2 + line * len(entries)
    x0, y0 = pad, pad
    x1, y1 = min(w - 1, x0 + width), min(h - 1, y0 + height)
    roi = img[y0:y1, x0:x1]
    roi[:] = (roi.astype(np.float32) * 0.45).astype(np.uint8)  # darken behind the text
    for i, (text, color) in enumerate(entries):
        yc = y0 + pad + line * i + line // 2
        cv2.line(img, (x0 + pad, yc), (x0 + pad + sw, yc), color, max(2, thick + 1), cv2.LINE_AA)
        cv2.putText(img, text, (x0 + 2 * pad + sw, yc + th // 2), font, scale, (255, 255, 255), thick, cv2.LINE_AA)


def _fit_prefix(text: str, room: int, font, scale: float, thick: int, suffix: str = "") -> int:
    """Length of the longest prefix of *text* that fits *room* pixels with *suffix* appended."""
    import cv2

    lo, hi = 0, len(text)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if cv2.getTextSize(text[:mid] + suffix, font, scale, thick)[0][0] <= room:
            lo = mid
        else:
            hi = mid - 1
    return lo


def _wrap(text: str, room: int, font, scale: float, thick: int, max_lines: int) -> list[str]:
    """Greedy word wrap into at most *max_lines* lines; the last one ends in '...' if cut."""
    lines: list[str] = []
    rest = text
    while rest and len(lines) < max_lines:
        n = _fit_prefix(rest, room, font, scale, thick)
        if len(lines) == max_lines - 1:
            if n < len(rest):
                rest = rest[: _fit_prefix(rest, room, font, scale, thick, "...")].rstrip() + "..."
            lines.append(rest)
            break
        if n < len(rest):
            cut = rest.rfind(" ", 0, n + 1)
            n = cut if cut > 0 else max(n, 1)
        lines.append(rest[:n].rstrip())
        rest = rest[n:].lstrip()
    return lines


def _draw_failure(img: np.ndarray, reason: str) -> None:
    import unicodedata

    import cv2

    h, w = img.shape[:2]
    red = (220, 20, 20)
    border = max(4, h // 150)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), red, border)
    font = cv2.FONT_HERSHEY_SIMPLEX
    text = f"registration failed: {reason}" if reason else "registration failed"
    # cv2's fonts have no glyphs outside ASCII (it would print '?'): transliterate.
    text = text.translate({0x2014: "-", 0x2013: "-", 0x2212: "-", 0xB1: "+/-", 0xB5: "u", 0xB0: " deg"})
    text = " ".join(unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii").split())
    line_h = max(24, h // 14)
    thick = max(1, line_h // 22)
    scale = line_h / 50.0
    room = w - 2 * border - 12
    lines = _wrap(text, room, font, scale, thick, max_lines=3)
    (_, th), _ = cv2.getTextSize("Ag", font, scale, thick)
    band = line_h * len(lines) + line_h // 3
    img[:band] = red
    for k, line in enumerate(lines):
        y = line_h // 6 + line_h * k + (line_h + th) // 2
        cv2.putText(img, line, (border + 6, y), font, scale, (255, 255, 255), thick, cv2.LINE_AA)


def render_overlay(
    left_rgb,
    organ_meshes_cam: dict | None,
    K,
    dist=None,
    status: str = "ok",
    reason: str = "",
    *,
    legend: bool = True,
    topology: dict | None = None,
    pool: Executor | None = None,
) -> np.ndarray:
    """The left image with the registered structures' outlines, or a failure banner.

    Parameters
    ----------
    left_rgb : (H, W, 3) uint8 array
        The left endoscope image (RGB; grayscale is accepted).
    organ_meshes_cam : dict
        ``organ -> (vertices (N, 3), faces (M, 3))`` in the left camera frame (mm).
    K, dist
        Left camera matrix and distortion coefficients (the image is the raw, distorted one).
    status, reason : str
        ``"ok"`` draws the outlines; anything else a red banner ``"registration failed:
        <reason>"`` and no outlines (a wrong overlay is worse than none).
    legend : bool
        Draw a legend of the outlined structures in the top-left corner.
    topology, pool : optional
        ``organ -> edge_topology(faces)``, when known; an Executor that finds about half the
        silhouettes while this thread finds the rest.

    Returns
    -------
    (H, W, 3) uint8 array
        A new image; *left_rgb* is not modified.
    """
    import cv2

    img = as_rgb_image(left_rgb).copy()
    h, w = img.shape[:2]
    if status != "ok":
        _draw_failure(img, reason)
        return img
    meshes = organ_meshes_cam or {}
    names = [k for k in OUTLINED_STRUCTURES if k in meshes] + sorted(k for k in meshes if is_tumor(k))
    lw = max(2, int(round(h / 512)))  # 2 px at 1024 rows
    entries = []
    outlines = _silhouettes({k: meshes[k] for k in names}, K, dist, (w, h), topology or {}, pool)
    for name in names:
        contours = outlines[name]
        r, g, b = (int(round(255 * float(c))) for c in organ_color(name)[:3])
        color = (r, g, b)
        if contours:
            polygons = [c.reshape(-1, 1, 2).astype(np.int32) for c in contours]
            cv2.drawContours(img, polygons, -1, color, lw + (1 if is_tumor(name) else 0), cv2.LINE_AA)
            entries.append((organ_display_name(name), color))
    if legend and entries:
        _draw_legend(img, entries)
    return img
