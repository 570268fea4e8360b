"""A small, dependency-free glTF 2.0 binary (``.glb``) writer, and ralpmr's scenes.

:class:`SceneBuilder` collects nodes, meshes, wireframes, textured meshes and
point clouds, and encodes them as one self-contained GLB (JSON chunk + binary
chunk, PNG textures embedded).  Meshes are kept as arrays until
:meth:`SceneBuilder.to_glb`, so a triangle budget can be enforced at write
time by decimating every mesh in proportion to its size
(:mod:`ralpmr.scene.decimate`).

Frames and units
----------------
All geometry is stored in millimetres in its own frame; the conversion to
what glTF viewers expect (metres, +Y up, looking down -Z) lives on one
top-level node so the data itself stays in the pipeline's frames:

- :func:`build_capture_scene`: the top-level node ``camera`` carries
  ``diag(0.001, -0.001, -0.001)``: the OpenCV left camera frame (x right,
  y down, z forward, mm) flipped to glTF's y-up / -z-forward convention and
  scaled to metres.  Everything below it is in left-camera mm; the ``preop``
  node carries ``T_mri_to_camera`` (patient LPS mm -> camera mm) and has one
  child per structure in patient LPS mm.  A glTF camera ``endoscope`` at the
  origin looks where the endoscope looked.
- :func:`build_planning_scene`: the top-level node ``mri`` maps patient
  LPS mm to a viewer facing the patient's front (glTF +X = patient left,
  +Y = superior, +Z = anterior, toward the viewer), scaled to metres.

Matrices are given as ordinary row-major 4x4 numpy arrays; they are written
column-major as glTF requires.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry import vertex_normals  # noqa: F401  (part of this module's API)

from .. import __version__
from ..io.atomic import atomic_write_bytes
from ..log import get_logger
from ..organs import is_tumor, organ_color, organ_display_name
from .decimate import _first_of_each, allocate_triangle_budget, clean_mesh, decimate_mesh

log = get_logger(__name__)

__all__ = [
    "SceneBuilder",
    "GlbSummary",
    "build_capture_scene",
    "build_planning_scene",
    "read_glb",
    "sanitize_extras",
    "T_CAMERA_TO_GLTF",
    "T_LPS_TO_GLTF",
    "DEFAULT_MAX_TRIANGLES",
]

#: The paper's scene budget (125,000 polygons keeps VR at 90 fps).
DEFAULT_MAX_TRIANGLES = 125_000

#: OpenCV camera mm -> glTF metres (y-up, -z forward).
T_CAMERA_TO_GLTF = np.diag([0.001, -0.001, -0.001, 1.0])

#: Patient LPS mm -> glTF metres for a viewer facing the patient: +X = L, +Y = S, +Z = A.
T_LPS_TO_GLTF = np.array(
    [[0.001, 0.0, 0.0, 0.0], [0.0, 0.0, 0.001, 0.0], [0.0, -0.001, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

#: Triangles kept for the prostate wireframe: a dense mesh drawn as lines looks solid
#: and would hide the structures inside it.
WIREFRAME_TRIANGLES = 3_000

#: Structures drawn without transparency in the scenes, whatever their table alpha.
_OPAQUE = ("urethra", "nvb_left", "nvb_right")

_GLB_MAGIC = 0x46546C67
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_FLOAT = 5126
_UNSIGNED_BYTE = 5121
_UNSIGNED_SHORT = 5123
_UNSIGNED_INT = 5125
_MODE_POINTS, _MODE_LINES, _MODE_TRIANGLES = 0, 1, 4
_LINEAR = 9729
_CLAMP_TO_EDGE = 33071
_UNLIT = "KHR_materials_unlit"

#: Key fragments that mark patient-identifying extras (matched case-insensitively).
_PATIENT_KEY_MARKS = ("patient", "birth", "mrn")


# --------------------------------------------------------------------------- helpers


def sanitize_extras(extras: Any, *, _path: str = "extras") -> Any:
    """JSON-safe copy of *extras* without anything that looks patient-identifying.

    Dict keys containing ``patient``, ``birth`` or ``mrn`` (any case) are dropped
    at every nesting level, with a warning naming them.  numpy values become
    plain numbers/lists, paths and other objects become strings, non-finite
    floats become ``None``.
    """
    if isinstance(extras, dict):
        out = {}
        for k, v in extras.items():
            key = str(k)
            if any(mark in key.lower() for mark in _PATIENT_KEY_MARKS):
                log.warning("scene extras: dropped patient-identifying key %s.%s", _path, key)
                continue
            out[key] = sanitize_extras(v, _path=f"{_path}.{key}")
        return out
    if isinstance(extras, (list, tuple)):
        return [sanitize_extras(v, _path=_path) for v in extras]
    if isinstance(extras, np.ndarray):
        return sanitize_extras(extras.tolist(), _path=_path)
    if isinstance(extras, (bool, np.bool_)):
        return bool(extras)
    if isinstance(extras, (int, np.integer)):
        return int(extras)
    if isinstance(extras, (float, np.floating)):
        return float(extras) if np.isfinite(extras) else None
    if extras is None or isinstance(extras, str):
        return extras
    if hasattr(extras, "isoformat"):
        return extras.isoformat()
    return str(extras)


def _as_vertices(vertices, what: str) -> np.ndarray:
    V = np.asarray(vertices, dtype=float)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"{what}: vertices must be (N, 3), got shape {V.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError(f"{what}: vertices contain NaN or infinite values")
    return V


def _as_faces(faces, n_vertices: int, what: str) -> np.ndarray:
    F = np.asarray(faces, dtype=np.int64)
    if F.size == 0:
        return F.reshape(0, 3)
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"{what}: faces must be (M, 3), got shape {F.shape}")
    if F.min() < 0 or F.max() >= n_vertices:
        raise ValueError(f"{what}: face indices out of range 0..{n_vertices - 1}")
    return F


def _rgba(color, what: str) -> tuple[float, float, float, float]:
    c = [float(v) for v in np.asarray(color, dtype=float).reshape(-1)]
    if len(c) == 3:
        c.append(1.0)
    if len(c) != 4 or not all(0.0 <= v <= 1.0 for v in c):
        raise ValueError(f"{what}: color must be RGB(A) in 0..1, got {color!r}")
    return (c[0], c[1], c[2], c[3])


def _unit(n: np.ndarray) -> np.ndarray:
    n = np.asarray(n, dtype=float)
    length = np.linalg.norm(n, axis=1)
    bad = ~(length > 1e-12)
    n = n / np.where(bad, 1.0, length)[:, None]
    n[bad] = (0.0, 0.0, 1.0)
    return n


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges of a triangle mesh, each once, as ``(E, 2)``."""
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(F) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    a = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    b = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    first = np.sort(_first_of_each(lo * (int(hi.max()) + 1) + hi))
    return np.stack([lo[first], hi[first]], axis=1)


_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


def _image_mime(data: bytes) -> str:
    if data[:8] == _PNG_MAGIC:
        return "image/png"
    if data[:3] == _JPEG_MAGIC:
        return "image/jpeg"
    raise ValueError("texture bytes are neither PNG nor JPEG")


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(h), int(w)
        i += 2 + length
    return None


def image_size_of(image) -> tuple[int, int] | None:
    """``(height, width)`` of an image array or of PNG/JPEG bytes (None if unreadable)."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        if data[:8] == _PNG_MAGIC and len(data) >= 24:
            w, h = struct.unpack(">II", data[16:24])
            return int(h), int(w)
        if data[:3] == _JPEG_MAGIC:
            return _jpeg_size(data)
        return None
    shape = np.asarray(image).shape
    return int(shape[0]), int(shape[1])


def _encode_texture(image, fmt: str) -> tuple[bytes, str]:
    """Image bytes and MIME type for a texture: encoded bytes pass through untouched."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        return data, _image_mime(data)
    import cv2

    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"texture image must be (H, W, 3) RGB, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    bgr = cv2.cvtColor(np.ascontiguousarray(img[:, :, :3]), cv2.COLOR_RGB2BGR)
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])
        mime = "image/jpeg"
    elif fmt == "png":
        from .overlay import png_params

        ok, buf = cv2.imencode(".png", bgr, png_params())
        mime = "image/png"
    else:
        raise ValueError(f"texture format must be 'png' or 'jpeg', got {fmt!r}")
    if not ok:  # pragma: no cover - cv2 failure
        raise RuntimeError("encoding of the texture failed")
    return buf.tobytes(), mime


def _matrix_list(M) -> list[float] | None:
    M = np.asarray(M, dtype=float)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ValueError(f"node matrix must be a finite 4x4, got shape {M.shape}")
    if not np.allclose(M[3], (0, 0, 0, 1)):
        raise ValueError("node matrix must be affine (last row 0, 0, 0, 1)")
    if np.allclose(M, np.eye(4), atol=0, rtol=0):
        return None
    return [float(v) for v in M.T.reshape(-1)]  # glTF is column-major


@dataclass
class _MeshRecord:
    kind: str  # "triangles" | "lines" | "textured" | "points"
    name: str
    vertices: np.ndarray
    faces: np.ndarray | None = None
    color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    normals: np.ndarray | None = None
    uv: np.ndarray | None = None
    image: np.ndarray | bytes | None = None
    texture_format: str = "png"
    colors: np.ndarray | None = None
    metallic: float = 0.0
    roughness: float = 0.6
    emissive: tuple[float, float, float] | None = None

    @property
    def n_triangles(self) -> int:
        return 0 if self.faces is None else len(self.faces)


@dataclass
class GlbSummary:
    """What :meth:`SceneBuilder.to_glb` wrote.

    Attributes
    ----------
    n_bytes : int
        GLB size.
    triangles : int
        Triangles in TRIANGLES primitives.
    lines, points : int
        Line segments and points written.
    decimated : dict
        ``name -> (faces before, faces after)`` for every mesh the budget reduced.
    max_triangles : int or None
        The budget applied.
    seconds : float
        Encoding time.
    path : Path or None
        Set by :meth:`SceneBuilder.write_glb`.
    """

    n_bytes: int = 0
    triangles: int = 0
    lines: int = 0
    points: int = 0
    decimated: dict[str, tuple[int, int]] = field(default_factory=dict)
    max_triangles: int | None = None
    seconds: float = 0.0
    path: Path | None = None

    def describe(self) -> str:
        """One line for logs and reports."""
        s = f"{self.triangles} triangles, {self.lines} lines, {self.points} points, {self.n_bytes / 1e6:.1f} MB"
        if self.decimated:
            parts = ", ".join(f"{k} {a}->{b}" for k, (a, b) in self.decimated.items())
            s += f"; decimated to fit {self.max_triangles} triangles: {parts}"
        return s


def mesh_fingerprint(a: np.ndarray) -> tuple:
    """Cheap content key of an array: shape, dtype, full sums and a CRC of ~2k sampled values.

    A full CRC of every pre-op mesh would cost ~1 ms per mesh per capture; sums
    are one vectorised pass and the sample pins the values' order.
    """
    import zlib

    flat = a.reshape(-1)
    sample = np.ascontiguousarray(flat[:: max(1, flat.size // 2048)])
    total = float(np.sum(flat, dtype=np.float64)) if flat.size else 0.0
    weighted = float(np.dot(flat[: 4096].astype(np.float64), np.arange(1, min(4096, flat.size) + 1)))
    return (a.shape, a.dtype.str, total, weighted, zlib.crc32(sample.data))


_DECIMATE_CACHE: dict[tuple, tuple] = {}
_CACHE_LOCK = threading.Lock()
_DECIMATE_CACHE_SIZE = 32


def _cached_decimate(V: np.ndarray, F: np.ndarray, target: int, method: str):
    """:func:`decimate_mesh`, remembered per (vertices, faces, target, method).

    The pre-op meshes are the same for every capture of a case, so re-rendering
    (nudge, reprocess) doesn't pay for their decimation again.  Results are
    shared, so callers must not modify them in place.
    """
    V = np.ascontiguousarray(V, dtype=float)
    F = np.ascontiguousarray(F, dtype=np.int64)
    key = (mesh_fingerprint(V), mesh_fingerprint(F), int(target), method)
    hit = _DECIMATE_CACHE.get(key)
    if hit is None:
        hit = decimate_mesh(V, F, target, method=method)
        with _CACHE_LOCK:  # reprocess may render from several threads
            while len(_DECIMATE_CACHE) >= _DECIMATE_CACHE_SIZE:
                _DECIMATE_CACHE.pop(next(iter(_DECIMATE_CACHE)))
            _DECIMATE_CACHE[key] = hit
    return hit


class _Buffer:
    """The GLB binary chunk: bufferViews aligned to 4 bytes."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.length) % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.length += pad
        v = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.parts.append(data)
        self.length += len(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, *, kind: str, target: int, normalized: bool = False,
                 minmax: bool = False) -> int:
        a = np.ascontiguousarray(array)
        comp = {np.dtype(np.float32): _FLOAT, np.dtype(np.uint8): _UNSIGNED_BYTE,
                np.dtype(np.uint16): _UNSIGNED_SHORT, np.dtype(np.uint32): _UNSIGNED_INT}[a.dtype]
        acc = {"bufferView": self.view(a.tobytes(), target), "componentType": comp,
               "count": int(a.shape[0]), "type": kind}
        if normalized:
            acc["normalized"] = True
        if minmax:
            acc["min"] = [float(v) for v in a.min(axis=0)]
            acc["max"] = [float(v) for v in a.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def indices(self, idx: np.ndarray, n_vertices: int) -> int:
        # 65535 is the uint16 primitive-restart value, so it may not be used as an index.
        dtype = np.uint16 if n_vertices <= 65535 else np.uint32
        return self.accessor(idx.reshape(-1).astype(dtype), kind="SCALAR", target=_ELEMENT_ARRAY_BUFFER)

    def data(self) -> bytes:
        return b"".join(self.parts)


# --------------------------------------------------------------------------- builder


class SceneBuilder:
    """Build a glTF 2.0 scene and encode it as a self-contained GLB.

    Parameters
    ----------
    extras : dict, optional
        Stored as the scene's ``extras`` (case id, capture id, time, software
        version, ...).  Keys that look patient-identifying are dropped
        (:func:`sanitize_extras`).

    Examples
    --------
    >>> sb = SceneBuilder({"case": "demo"})
    >>> root = sb.add_node("root", matrix=np.diag([0.001, 0.001, 0.001, 1]))
    >>> sb.add_mesh("tri", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], (1, 0, 0, 1), parent=root)
    1
    >>> glb = sb.to_glb()
    """

    def __init__(self, extras: dict | None = None) -> None:
        self.extras = sanitize_extras(dict(extras or {}))
        self._nodes: list[dict] = []
        self._meshes: dict[int, _MeshRecord] = {}
        self._cameras: list[dict] = []
        self._texture_cache: dict[tuple[int, str], tuple[bytes, str]] = {}
        self.last_summary: GlbSummary | None = None

    # ---- nodes

    def add_node(self, name: str, matrix=None, parent: int | None = None, *, extras: dict | None = None) -> int:
        """Add an empty node; returns its id (to use as *parent* of later nodes).

        *matrix* is a row-major 4x4 affine transform (child frame -> parent frame);
        *extras* (sanitised like the scene's) is stored on the node.
        """
        if parent is not None and not (0 <= parent < len(self._nodes)):
            raise ValueError(f"node {name!r}: unknown parent id {parent}")
        node: dict[str, Any] = {"name": str(name), "children": []}
        if matrix is not None:
            m = _matrix_list(matrix)
            if m is not None:
                node["matrix"] = m
        if extras:
            node["extras"] = sanitize_extras(dict(extras))
        node["_parent"] = parent
        self._nodes.append(node)
        nid = len(self._nodes) - 1
        if parent is not None:
            self._nodes[parent]["children"].append(nid)
        return nid

    def set_node_extras(self, node_id: int, extras: dict) -> None:
        """Merge *extras* (sanitised) into node *node_id*'s ``extras``."""
        node = self._nodes[node_id]
        node["extras"] = {**node.get("extras", {}), **sanitize_extras(dict(extras))}

    def node_id(self, name: str) -> int:
        """Id of the first node called *name* (KeyError if none)."""
        for i, n in enumerate(self._nodes):
            if n["name"] == name:
                return i
        raise KeyError(name)

    @property
    def node_names(self) -> list[str]:
        return [n["name"] for n in self._nodes]

    def _attach(self, name: str, record: _MeshRecord, parent: int | None, matrix=None) -> int:
        nid = self.add_node(name, matrix=matrix, parent=parent)
        self._meshes[nid] = record
        return nid

    # ---- geometry

    def add_mesh(
        self,
        name: str,
        vertices,
        faces,
        color_rgba,
        *,
        wireframe: bool = False,
        parent: int | None = None,
        normals=None,
        metallic: float = 0.0,
        roughness: float = 0.6,
        emissive=None,
    ) -> int:
        """Add a triangle mesh with a PBR material (or its edges as LINES).

        Parameters
        ----------
        name : str
            Node and mesh name.
        vertices : (N, 3) array
        faces : (M, 3) integer array
        color_rgba : RGB or RGBA in 0..1
            Alpha < 1 gives ``alphaMode: BLEND`` and a double-sided material.
        wireframe : bool
            Write the mesh's unique edges as a LINES primitive (unlit) instead
            of triangles.
        parent : int, optional
            Parent node id.
        normals : (N, 3) array, optional
            Vertex normals; computed (area-weighted) when omitted.
        metallic, roughness : float
            PBR factors.
        emissive : RGB in 0..1, optional
            Emissive factor (makes a structure glow regardless of lighting).

        Returns
        -------
        int
            The node id.
        """
        V = _as_vertices(vertices, name)
        F = _as_faces(faces, len(V), name)
        N = None
        if normals is not None and not wireframe:
            N = np.asarray(normals, dtype=float)
            if N.shape != V.shape:
                raise ValueError(f"{name}: normals must have the shape of vertices {V.shape}, got {N.shape}")
        rec = _MeshRecord(
            kind="lines" if wireframe else "triangles", name=str(name), vertices=V, faces=F,
            color=_rgba(color_rgba, name), normals=N, metallic=float(metallic), roughness=float(roughness),
            emissive=None if emissive is None else tuple(float(v) for v in emissive),
        )
        return self._attach(name, rec, parent)

    def add_textured_mesh(self, name: str, vertices, faces, uv, image_rgb, *, parent: int | None = None,
                          texture_format: str = "png") -> int:
        """Add a mesh textured with an image (embedded in the GLB), unlit (``KHR_materials_unlit``).

        Parameters
        ----------
        name : str
        vertices : (N, 3) array
        faces : (M, 3) integer array
        uv : (N, 2) array
            Texture coordinates in glTF's convention: ``(0, 0)`` is the
            top-left corner of the image, ``(1, 1)`` the bottom-right (pixel
            column ``x`` has ``u = (x + 0.5) / width``).
        image_rgb : (H, W, 3) uint8 array, or PNG/JPEG bytes
            The texture.  Encoded bytes (e.g. the capture's ``left.png`` read
            from disk) are embedded as they are, which saves the PNG encoding
            (~30-100 ms for 1280x1024 on 2 cores).
        parent : int, optional
        texture_format : {"png", "jpeg"}
            How an array is encoded (lossless PNG by default; JPEG is ~10x
            faster to encode and ~20x smaller).
        """
        V = _as_vertices(vertices, name)
        F = _as_faces(faces, len(V), name)
        UV = np.asarray(uv, dtype=float)
        if UV.shape != (len(V), 2) or not np.all(np.isfinite(UV)):
            raise ValueError(f"{name}: uv must be finite (N, 2) with N = {len(V)}, got shape {UV.shape}")
        if isinstance(image_rgb, (bytes, bytearray, memoryview)):
            img = bytes(image_rgb)
            _image_mime(img)  # fail now, not at write time
        else:
            img = np.asarray(image_rgb)
            if img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1:
                raise ValueError(f"{name}: texture image must be (H, W, 3), got shape {img.shape}")
            if texture_format not in ("png", "jpeg"):
                raise ValueError(f"{name}: texture_format must be 'png' or 'jpeg', got {texture_format!r}")
        rec = _MeshRecord(kind="textured", name=str(name), vertices=V, faces=F, uv=UV, image=img,
                          texture_format=texture_format)
        return self._attach(name, rec, parent)

    def add_points(self, name: str, vertices, colors=None, parent: int | None = None) -> int:
        """Add a point cloud (POINTS primitive); *colors* ``(N, 3|4)`` in 0..1 or 0..255 (uint8)."""
        V = _as_vertices(vertices, name)
        C = None
        if colors is not None:
            C = np.asarray(colors)
            if C.ndim != 2 or C.shape[0] != len(V) or C.shape[1] not in (3, 4):
                raise ValueError(f"{name}: colors must be (N, 3) or (N, 4), got shape {C.shape}")
            if C.dtype != np.uint8:
                C = np.clip(np.round(np.asarray(C, dtype=float) * 255.0), 0, 255).astype(np.uint8)
            if C.shape[1] == 3:
                C = np.concatenate([C, np.full((len(C), 1), 255, np.uint8)], axis=1)
        rec = _MeshRecord(kind="points", name=str(name), vertices=V, colors=C)
        return self._attach(name, rec, parent)

    # ---- budget

    def triangle_counts(self) -> dict[int, int]:
        """Triangles per mesh node, as counted against the budget.

        Wireframes (LINES) and points don't count: the budget bounds the
        triangles a viewer rasterises (the paper's 125k polygons).
        """
        return {nid: r.n_triangles for nid, r in self._meshes.items() if r.kind in ("triangles", "textured")}

    def _decimated_records(self, max_triangles: int | None, method: str) -> tuple[dict[int, _MeshRecord], dict]:
        counts = self.triangle_counts()
        if max_triangles is None or sum(counts.values()) <= max_triangles:
            return dict(self._meshes), {}
        targets = allocate_triangle_budget({str(k): v for k, v in counts.items()}, int(max_triangles))
        out = dict(self._meshes)
        report = {}
        for nid, n in counts.items():
            target = targets[str(nid)]
            if target >= n:
                continue
            r = self._meshes[nid]
            # Textured meshes keep original vertices so their uv stays valid.
            m = "cluster" if r.kind == "textured" else method
            V, F, kept = _cached_decimate(r.vertices, r.faces, target, m)
            new = _MeshRecord(**{**r.__dict__, "vertices": V, "faces": F})
            if r.uv is not None:
                new.uv = r.uv[kept]
            if r.normals is not None:
                new.normals = r.normals[kept] if kept is not None else None
            out[nid] = new
            report[r.name] = (n, len(F))
        return out, report

    # ---- encoding

    def to_glb(self, max_triangles: int | None = DEFAULT_MAX_TRIANGLES, *, decimation: str = "cluster") -> bytes:
        """Encode the scene as GLB bytes.

        Parameters
        ----------
        max_triangles : int or None
            Triangle budget; meshes are decimated in proportion to their size
            to fit (``None``: no limit).  What was done is in
            :attr:`last_summary` (a :class:`GlbSummary`) and logged.
        decimation : {"cluster", "quadric"}
            ``"cluster"`` (fast, see :func:`~ralpmr.scene.decimate.cluster_decimate`)
            or ``"quadric"`` (Open3D, nicer but slower; textured meshes always use clustering).
        """
        t0 = time.perf_counter()
        records, decimated = self._decimated_records(max_triangles, decimation)
        buf = _Buffer()
        materials: list[dict] = []
        meshes: list[dict] = []
        textures: list[dict] = []
        images: list[dict] = []
        samplers: list[dict] = []
        used_unlit = False
        summary = GlbSummary(decimated=decimated, max_triangles=max_triangles)

        nodes_json = []
        for nid, node in enumerate(self._nodes):
            nj = {k: v for k, v in node.items() if not k.startswith("_") and k != "children"}
            if node["children"]:
                nj["children"] = list(node["children"])
            rec = records.get(nid)
            if rec is not None:
                prim, mat, unlit = self._encode_primitive(rec, buf, textures, images, samplers, summary)
                if prim is None:
                    log.warning("scene: %s has no geometry left; written as an empty node", rec.name)
                else:
                    used_unlit |= unlit
                    materials.append(mat)
                    prim["material"] = len(materials) - 1
                    meshes.append({"name": rec.name, "primitives": [prim]})
                    nj["mesh"] = len(meshes) - 1
            nodes_json.append(nj)

        roots = [i for i, n in enumerate(self._nodes) if n["_parent"] is None]
        scene_extras = dict(self.extras)
        scene_extras["triangles"] = summary.triangles
        if max_triangles is not None:
            scene_extras["triangle_budget"] = int(max_triangles)
        if decimated:
            scene_extras["decimated"] = {k: list(v) for k, v in decimated.items()}
        scene: dict[str, Any] = {"name": "ralpmr", "extras": scene_extras}
        if roots:  # glTF requires non-empty node lists when present
            scene["nodes"] = roots
        gltf: dict[str, Any] = {
            "asset": {"version": "2.0", "generator": f"ralpmr {__version__}"},
            "scene": 0,
            "scenes": [scene],
        }
        if nodes_json:
            gltf["nodes"] = nodes_json
        if self._cameras:
            gltf["cameras"] = self._cameras
        for key, val in (("meshes", meshes), ("materials", materials), ("textures", textures),
                         ("images", images), ("samplers", samplers), ("accessors", buf.accessors),
                         ("bufferViews", buf.views)):
            if val:
                gltf[key] = val
        if used_unlit:
            gltf["extensionsUsed"] = [_UNLIT]
        bin_data = buf.data()
        if bin_data:
            gltf["buffers"] = [{"byteLength": len(bin_data)}]
        glb = _pack_glb(gltf, bin_data)
        summary.n_bytes = len(glb)
        summary.seconds = time.perf_counter() - t0
        self.last_summary = summary
        if decimated:
            log.info("scene: %s", summary.describe())
        else:
            log.debug("scene: %s", summary.describe())
        return glb

    def add_camera(self, name: str, yfov_rad: float, aspect_ratio: float, *, znear: float = 0.001,
                   zfar: float | None = 10.0, parent: int | None = None, matrix=None) -> int:
        """Add a perspective glTF camera node (looks down its local -Z, +Y up; units of its frame)."""
        cam: dict[str, Any] = {"yfov": float(yfov_rad), "znear": float(znear), "aspectRatio": float(aspect_ratio)}
        if zfar is not None:
            cam["zfar"] = float(zfar)
        self._cameras.append({"type": "perspective", "name": str(name), "perspective": cam})
        nid = self.add_node(name, matrix=matrix, parent=parent)
        self._nodes[nid]["camera"] = len(self._cameras) - 1
        return nid

    def _encode_primitive(self, rec: _MeshRecord, buf: _Buffer, textures, images, samplers, summary):
        if rec.kind == "points":
            if len(rec.vertices) == 0:
                return None, None, False
            P = rec.vertices.astype(np.float32)
            attrs = {"POSITION": buf.accessor(P, kind="VEC3", target=_ARRAY_BUFFER, minmax=True)}
            if rec.colors is not None:
                attrs["COLOR_0"] = buf.accessor(rec.colors, kind="VEC4", target=_ARRAY_BUFFER, normalized=True)
            summary.points += len(P)
            mat = {"name": rec.name, "pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1],
                   "metallicFactor": 0.0, "roughnessFactor": 1.0}, "extensions": {_UNLIT: {}}}
            return {"attributes": attrs, "mode": _MODE_POINTS}, mat, True

        V, F, kept = clean_mesh(rec.vertices, rec.faces, dedupe=False)
        if len(F) == 0:
            return None, None, False
        P = V.astype(np.float32)
        attrs = {"POSITION": buf.accessor(P, kind="VEC3", target=_ARRAY_BUFFER, minmax=True)}
        r, g, b, a = rec.color
        pbr = {"baseColorFactor": [r, g, b, a], "metallicFactor": rec.metallic, "roughnessFactor": rec.roughness}
        mat: dict[str, Any] = {"name": rec.name, "pbrMetallicRoughness": pbr}
        if a < 1.0:
            mat["alphaMode"] = "BLEND"
            mat["doubleSided"] = True
        if rec.emissive is not None:
            mat["emissiveFactor"] = list(rec.emissive)

        if rec.kind == "lines":
            E = unique_edges(F)
            prim = {"attributes": attrs, "indices": buf.indices(E, len(P)), "mode": _MODE_LINES}
            mat["extensions"] = {_UNLIT: {}}
            summary.lines += len(E)
            return prim, mat, True

        summary.triangles += len(F)
        if rec.kind == "textured":
            attrs["TEXCOORD_0"] = buf.accessor(rec.uv[kept].astype(np.float32), kind="VEC2", target=_ARRAY_BUFFER)
            key = (id(rec.image), rec.texture_format)  # decimated copies share the image object
            if key not in self._texture_cache:
                self._texture_cache[key] = _encode_texture(rec.image, rec.texture_format)
            data, mime = self._texture_cache[key]
            images.append({"name": rec.name, "bufferView": buf.view(data), "mimeType": mime})
            if not samplers:
                samplers.append({"magFilter": _LINEAR, "minFilter": _LINEAR,
                                 "wrapS": _CLAMP_TO_EDGE, "wrapT": _CLAMP_TO_EDGE})
            textures.append({"sampler": 0, "source": len(images) - 1})
            mat = {"name": rec.name, "doubleSided": True, "extensions": {_UNLIT: {}},
                   "pbrMetallicRoughness": {"baseColorTexture": {"index": len(textures) - 1},
                                            "metallicFactor": 0.0, "roughnessFactor": 1.0}}
            prim = {"attributes": attrs, "indices": buf.indices(F, len(P)), "mode": _MODE_TRIANGLES}
            return prim, mat, True

        N = rec.normals[kept] if rec.normals is not None else vertex_normals(V, F)
        attrs["NORMAL"] = buf.accessor(_unit(N).astype(np.float32), kind="VEC3", target=_ARRAY_BUFFER)
        prim = {"attributes": attrs, "indices": buf.indices(F, len(P)), "mode": _MODE_TRIANGLES}
        return prim, mat, False

    def write_glb(self, path: str | os.PathLike, max_triangles: int | None = DEFAULT_MAX_TRIANGLES, *,
                  decimation: str = "cluster") -> GlbSummary:
        """Encode (see :meth:`to_glb`) and write *path* atomically; returns the :class:`GlbSummary`."""
        glb = self.to_glb(max_triangles, decimation=decimation)
        atomic_write_bytes(path, glb)
        assert self.last_summary is not None
        self.last_summary.path = Path(path)
        return self.last_summary


def _pack_glb(gltf: dict, bin_data: bytes) -> bytes:
    js = json.dumps(gltf, separators=(",", ":"), allow_nan=False).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    chunks = struct.pack("<II", len(js), _CHUNK_JSON) + js
    if bin_data:
        bin_padded = bin_data + b"\0" * ((-len(bin_data)) % 4)
        chunks += struct.pack("<II", len(bin_padded), _CHUNK_BIN) + bin_padded
    return struct.pack("<III", _GLB_MAGIC, 2, 12 + len(chunks)) + chunks


def read_glb(data: bytes | str | os.PathLike) -> tuple[dict, bytes]:
    """Split a GLB into its JSON document and binary chunk (for tests and inspection).

    Raises
    ------
    ValueError
        If the bytes are not a valid GLB 2.0 container.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        data = Path(data).read_bytes()
    data = bytes(data)
    if len(data) < 20:
        raise ValueError("not a GLB: too short")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC or version != 2 or length != len(data):
        raise ValueError("not a GLB 2.0 file (bad header)")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    if jtype != _CHUNK_JSON:
        raise ValueError("GLB: first chunk is not JSON")
    gltf = json.loads(data[20 : 20 + jlen])
    off = 20 + jlen
    bin_data = b""
    if off < len(data):
        blen, btype = struct.unpack_from("<II", data, off)
        if btype != _CHUNK_BIN:
            raise ValueError("GLB: second chunk is not BIN")
        bin_data = data[off + 8 : off + 8 + blen]
    return gltf, bin_data


def accessor_array(gltf: dict, bin_data: bytes, index: int) -> np.ndarray:
    """Decode accessor *index* of a GLB read with :func:`read_glb` as a numpy array."""
    acc = gltf["accessors"][index]
    view = gltf["bufferViews"][acc["bufferView"]]
    dtype = {_FLOAT: np.float32, _UNSIGNED_BYTE: np.uint8, _UNSIGNED_SHORT: np.uint16, _UNSIGNED_INT: np.uint32}[
        acc["componentType"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    a = np.frombuffer(bin_data, dtype=dtype, count=acc["count"] * width, offset=start)
    return a.reshape(acc["count"], width) if width > 1 else a


# --------------------------------------------------------------------------- ralpmr scenes


def _structure_order(names) -> list[str]:
    """Opaque structures first, transparent ones last, tumours after the prostate."""
    def key(k):
        if k == "prostate":
            return (0, k)
        if is_tumor(k):
            return (1, k)
        return (2 if organ_color(k)[3] >= 1.0 or k in _OPAQUE else 3, k)
    return sorted(names, key=key)


def _check_mesh_dict(organ_meshes: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name, mesh in (organ_meshes or {}).items():
        try:
            V, F = mesh
        except (TypeError, ValueError):
            raise ValueError(f"organ mesh {name!r} must be a (vertices, faces) pair") from None
        out[str(name)] = (_as_vertices(V, name), _as_faces(F, len(np.asarray(V)), name))
    return out


def _add_structures(sb: SceneBuilder, organ_meshes: dict, parent: int, wireframe_triangles: int) -> None:
    for name in _structure_order(organ_meshes):
        V, F = organ_meshes[name]
        display = organ_display_name(name)
        if name == "prostate":
            # A dense wireframe looks solid; thin it so what is inside and behind shows.
            if len(F) > wireframe_triangles:
                V, F, _ = _cached_decimate(V, F, wireframe_triangles, "cluster")
            nid = sb.add_mesh(name, V, F, organ_color(name)[:3] + (1.0,), wireframe=True, parent=parent)
        elif is_tumor(name):
            # Saturated, opaque and glowing: unmistakable under any lighting.
            nid = sb.add_mesh(name, V, F, (1.0, 0.0, 0.05, 1.0), parent=parent, emissive=(0.7, 0.0, 0.0),
                              roughness=0.4)
        else:
            rgba = organ_color(name)
            if name in _OPAQUE:
                rgba = rgba[:3] + (1.0,)
            nid = sb.add_mesh(name, V, F, rgba, parent=parent)
        sb.set_node_extras(nid, {"organ": name, "display_name": display})


def _base_extras(extras: dict | None, kind: str) -> dict:
    out = {"software": f"ralpmr {__version__}", "scene": kind}
    out.update(extras or {})
    out.setdefault("created_utc", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    return out


def build_capture_scene(
    organ_meshes: dict,
    T_mri_to_camera,
    surface=None,
    extras: dict | None = None,
    *,
    camera_matrix=None,
    image_size=None,
    wireframe_triangles: int = WIREFRAME_TRIANGLES,
    texture_format: str = "png",
) -> SceneBuilder:
    """The intra-operative scene in the left camera frame.

    Parameters
    ----------
    organ_meshes : dict
        ``organ -> (vertices (N, 3), faces (M, 3))`` in patient LPS mm, keyed
        as in :mod:`ralpmr.organs`.
    T_mri_to_camera : (4, 4) array
        Registration result, patient LPS mm -> left camera mm; carried by the
        ``preop`` node so the models stay in MRI coordinates in the file.
    surface : tuple, optional
        ``(vertices (N, 3) camera mm, faces (M, 3), uv (N, 2), image)``, the
        stereo surface textured with the left image (unlit).  *image* is an
        RGB array or the PNG/JPEG file bytes (embedded as they are: fastest),
        *uv* as in :meth:`SceneBuilder.add_textured_mesh`.
    extras : dict, optional
        Case id, capture id, time, ...; patient-identifying keys are dropped.
    camera_matrix : (3, 3) array, optional
        Left camera intrinsics; with it (and the surface image for the aspect
        ratio) an ``endoscope`` glTF camera is added at the camera origin.
    image_size : (width, height), optional
        The left image size in pixels, for the camera when there is no surface
        image (default: the surface image's size, else twice the principal point).
    wireframe_triangles : int
        Triangles the prostate is thinned to before being drawn as lines.
    texture_format : {"png", "jpeg"}
        Encoding of an array *image*.

    Returns
    -------
    SceneBuilder
        Call ``.write_glb(path)`` (125k-triangle budget by default).

    Notes
    -----
    Node tree::

        camera  (matrix diag(0.001, -0.001, -0.001): OpenCV mm -> glTF metres, y-up)
        ├── preop  (matrix T_mri_to_camera)
        │   ├── prostate  (LINES)
        │   ├── tumor_1, urethra, nvb_left, nvb_right, ... (PBR triangles)
        │   └── bladder, rectum, seminal_vesicles  (semi-transparent)
        └── stereo_surface  (textured, KHR_materials_unlit)
        endoscope  (glTF camera at the left camera centre, if camera_matrix is given)
    """
    T = np.asarray(T_mri_to_camera, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_mri_to_camera must be a finite 4x4 matrix, got shape {T.shape}")
    meshes = _check_mesh_dict(organ_meshes)
    sb = SceneBuilder(_base_extras(extras, "capture"))
    root = sb.add_node("camera", matrix=T_CAMERA_TO_GLTF, extras={
        "frame": "left camera (OpenCV x right, y down, z forward), mm",
        "to_gltf": "diag(0.001, -0.001, -0.001): metres, y up, -z forward"})
    preop = sb.add_node("preop", matrix=T, parent=root,
                        extras={"frame": "MRI (DICOM LPS), mm", "T_mri_to_camera": T.tolist()})
    _add_structures(sb, meshes, preop, wireframe_triangles)
    image_hw = None
    if surface is not None:
        try:
            V, F, uv, image = surface
        except (TypeError, ValueError):
            raise ValueError("surface must be (vertices, faces, uv, image_rgb)") from None
        image_hw = image_size_of(image)
        if len(np.asarray(F)):
            sid = sb.add_textured_mesh("stereo_surface", V, F, uv, image, parent=root,
                                       texture_format=texture_format)
            sb.set_node_extras(sid, {"frame": "left camera mm", "texture": "left image"})
    if camera_matrix is not None:
        K = np.asarray(camera_matrix, dtype=float)
        if image_size is not None:
            image_hw = (int(image_size[1]), int(image_size[0]))
        h, w = image_hw if image_hw is not None else (2 * K[1, 2], 2 * K[0, 2])
        if K.shape != (3, 3) or not (h > 0 and w > 0 and K[1, 1] > 0):
            raise ValueError("camera_matrix must be a 3x3 camera matrix (and the image size known)")
        yfov = 2.0 * np.arctan2(h / 2.0, K[1, 1])
        # Top level, unscaled: glTF cameras look down -Z with +Y up, which is where the
        # `camera` root sends OpenCV +z (forward) and -y (image up).
        cam = sb.add_camera("endoscope", yfov, w / h, znear=0.001, zfar=2.0)
        # glTF cameras are centred; the intrinsics let a viewer match the overlay exactly (off-centre principal point).
        sb.set_node_extras(cam, {"K": K.tolist(), "image_size": [int(w), int(h)],
                                 "frame": "left camera centre, looking along OpenCV +z"})
    return sb


def build_planning_scene(
    organ_meshes: dict, extras: dict | None = None, *, wireframe_triangles: int = WIREFRAME_TRIANGLES
) -> SceneBuilder:
    """The pre-operative scene: the structures in patient LPS mm, same look as the capture scene.

    The top-level node ``mri`` carries :data:`T_LPS_TO_GLTF` (viewer faces
    the patient's front, +Y superior, metres); its child ``preop`` holds one
    node per structure.  Write with ``.write_glb(path, decimation="quadric")``
    for the best-looking decimation when time doesn't matter.
    """
    meshes = _check_mesh_dict(organ_meshes)
    sb = SceneBuilder(_base_extras(extras, "planning"))
    root = sb.add_node("mri", matrix=T_LPS_TO_GLTF, extras={
        "frame": "MRI (DICOM LPS), mm", "to_gltf": "+X = left, +Y = superior, +Z = anterior, metres"})
    preop = sb.add_node("preop", parent=root)
    _add_structures(sb, meshes, preop, wireframe_triangles)
    return sb
