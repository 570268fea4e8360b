"""Binary PLY for point clouds and triangle meshes (plain numpy arrays).

Coordinates are written as float32 (sub-micrometre precision in mm at these
extents), colours as uint8 RGB, faces as int32 triangles.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputDataError
from .atomic import atomic_write_bytes


def _header(n_vertices: int, has_normals: bool, has_colors: bool, n_faces: int, comments) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0"]
    lines += [f"comment {c}" for c in comments]
    lines += [f"element vertex {n_vertices}", "property float x", "property float y", "property float z"]
    if has_normals:
        lines += ["property float nx", "property float ny", "property float nz"]
    if has_colors:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    if n_faces:
        lines += [f"element face {n_faces}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def encode_ply(vertices, faces=None, colors=None, normals=None, comments=()) -> bytes:
    """Encode vertices (N×3), optional faces (M×3), colours (N×3 uint8 or 0..1 float), normals."""
    v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(len(v), dtype=fields)
    rec["x"], rec["y"], rec["z"] = v[:, 0], v[:, 1], v[:, 2]
    if normals is not None:
        n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        rec["nx"], rec["ny"], rec["nz"] = n[:, 0], n[:, 1], n[:, 2]
    if colors is not None:
        c = np.asarray(colors)
        if c.dtype.kind == "f":
            c = np.clip(np.round(c * 255.0), 0, 255)
        c = c.astype(np.uint8).reshape(-1, 3)
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    n_faces = 0 if faces is None else len(faces)
    out = [_header(len(v), normals is not None, colors is not None, n_faces, comments), rec.tobytes()]
    if n_faces:
        f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        frec = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        frec["n"] = 3
        frec["i"] = f
        out.append(frec.tobytes())
    return b"".join(out)


def write_ply(path: str | os.PathLike, vertices, faces=None, colors=None, normals=None, comments=()) -> Path:
    """Write a point cloud or triangle mesh as binary PLY, atomically."""
    return atomic_write_bytes(path, encode_ply(vertices, faces, colors, normals, comments))


_PLY_TYPES = {
    "char": "i1",
    "uchar": "u1",
    "short": "<i2",
    "ushort": "<u2",
    "int": "<i4",
    "uint": "<u4",
    "float": "<f4",
    "double": "<f8",
    "int8": "i1",
    "uint8": "u1",
    "int16": "<i2",
    "uint16": "<u2",
    "int32": "<i4",
    "uint32": "<u4",
    "float32": "<f4",
    "float64": "<f8",
}


def _read_binary_le(data: bytes) -> dict | None:
    """Fast path for binary little-endian PLY with triangle faces (what ralpmr writes); None otherwise."""
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        return None
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        return None
    elements: list[list] = []
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            elements.append([parts[1], int(parts[2]), []])
        elif parts[:1] == ["property"] and elements:
            elements[-1][2].append(parts[1:])
    offset = end + len(b"end_header\n")
    out: dict[str, np.ndarray | None] = {"vertices": None, "faces": None, "colors": None, "normals": None}
    for name, count, props in elements:
        if name == "vertex":
            if any(p[0] == "list" for p in props):
                return None
            dtype = np.dtype([(p[1], _PLY_TYPES[p[0]]) for p in props])
            rec = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
            offset += dtype.itemsize * count
            out["vertices"] = np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(float)
            if {"nx", "ny", "nz"} <= set(dtype.names or ()):
                out["normals"] = np.column_stack([rec["nx"], rec["ny"], rec["nz"]]).astype(float)
            if {"red", "green", "blue"} <= set(dtype.names or ()):
                out["colors"] = np.column_stack([rec["red"], rec["green"], rec["blue"]]).astype(np.uint8)
        elif name == "face" and count:
            if len(props) != 1 or props[0][0] != "list":
                return None
            ct, it = _PLY_TYPES[props[0][1]], _PLY_TYPES[props[0][2]]
            dtype = np.dtype([("n", ct), ("i", it, (3,))])
            rec = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
            if np.any(rec["n"] != 3):
                return None
            offset += dtype.itemsize * count
            out["faces"] = rec["i"].astype(np.int64)
        elif count:
            return None
    if out["vertices"] is None or offset > len(data):
        return None
    return out


def read_ply(path: str | os.PathLike) -> dict:
    """Read a PLY file (ralpmr's own binary layout directly, any other variant through trimesh).

    Returns
    -------
    dict
        ``vertices`` (N×3 float64), ``faces`` (M×3 int or None), ``colors``
        (N×3 uint8 or None), ``normals`` (N×3 or None).
    """
    path = Path(path)
    if not path.is_file():
        raise InputDataError("no such PLY file", path=path)
    try:
        fast = _read_binary_le(path.read_bytes())
    except (ValueError, KeyError):
        fast = None
    if fast is not None:
        return _checked(fast, path)
    import trimesh

    try:
        geom = trimesh.load(path, process=False, file_type="ply")
    except Exception as exc:  # trimesh raises many types on malformed files
        raise InputDataError(f"not a readable PLY file ({exc})", path=path) from exc
    vertices = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = None
    normals = None
    colors = None
    if isinstance(geom, trimesh.Trimesh):
        faces = np.asarray(geom.faces, dtype=np.int64) if len(geom.faces) else None
        vc = getattr(geom.visual, "vertex_colors", None)
        if vc is not None and len(vc) == len(vertices) and getattr(geom.visual, "kind", None) == "vertex":
            colors = np.asarray(vc)[:, :3].astype(np.uint8)
    else:
        c = getattr(geom, "colors", None)
        if c is not None and len(c) == len(vertices):
            colors = np.asarray(c)[:, :3].astype(np.uint8)
    raw = getattr(geom, "metadata", {}).get("_ply_raw", {}).get("vertex", {}).get("data")
    names = raw.dtype.names if isinstance(raw, np.ndarray) else (tuple(raw) if isinstance(raw, dict) else None)
    if names and {"nx", "ny", "nz"} <= set(names):
        normals = np.column_stack([np.asarray(raw[k], dtype=float).ravel() for k in ("nx", "ny", "nz")])
    return _checked({"vertices": vertices, "faces": faces, "colors": colors, "normals": normals}, path)


def _checked(ply: dict, path: Path) -> dict:
    """*ply* when its geometry is usable; InputDataError naming *path* for what a garbled file holds.

    A garbled binary PLY still parses: its faces then index vertices that do not exist (a traceback
    far away, in whatever draws them) and its coordinates may be NaN or infinite.
    """
    vertices, faces = ply["vertices"], ply["faces"]
    if not np.all(np.isfinite(vertices)):
        raise InputDataError(
            f"{int(np.sum(~np.isfinite(vertices).all(axis=1)))} vertices are not finite (corrupt?)", path=path
        )
    if faces is not None and faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        bad = int(np.sum((faces < 0).any(axis=1) | (faces >= len(vertices)).any(axis=1)))
        raise InputDataError(f"{bad} faces index vertices the file does not have (corrupt?)", path=path)
    return ply
