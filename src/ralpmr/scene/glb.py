"""The glTF 2.0 binary container (``.glb``): buffer packing, the two-chunk file, and reading it back.

Our own rather than pygltflib, which is slower on the capture path (``docs/scene.md``).  Matrices
are row-major 4x4 numpy arrays in the rest of the package; glTF stores them column-major.
"""

from __future__ import annotations

import json
import struct

import numpy as np

__all__ = ["GlbBuffer", "pack_glb", "read_glb", "accessor_array", "matrix_list"]

GLB_MAGIC = 0x46546C67
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963
FLOAT = 5126
UNSIGNED_BYTE = 5121
UNSIGNED_SHORT = 5123
UNSIGNED_INT = 5125
MODE_POINTS, MODE_LINES, MODE_TRIANGLES = 0, 1, 4
LINEAR = 9729
CLAMP_TO_EDGE = 33071

_COMPONENT_TYPES: dict[np.dtype, int] = {
    np.dtype(np.float32): FLOAT,
    np.dtype(np.uint8): UNSIGNED_BYTE,
    np.dtype(np.uint16): UNSIGNED_SHORT,
    np.dtype(np.uint32): UNSIGNED_INT,
}
_DTYPES: dict[int, np.dtype] = {code: dtype for dtype, code in _COMPONENT_TYPES.items()}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class GlbBuffer:
    """The GLB binary chunk being built: bufferViews aligned to 4 bytes, and their accessors."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def copy(self) -> GlbBuffer:
        """A copy to append to (the parts and records already in it are shared)."""
        out = GlbBuffer()
        out.parts, out.views, out.accessors = list(self.parts), list(self.views), list(self.accessors)
        out.length = self.length
        return out

    def view(self, data: bytes, target: int | None = None) -> int:
        """Append *data* as a new bufferView; returns its index."""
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

    def accessor(
        self, array: np.ndarray, *, kind: str, target: int, normalized: bool = False, minmax: bool = False
    ) -> int:
        """Append *array* (float32, uint8, uint16 or uint32) as an accessor of type *kind*; returns its index."""
        a = np.ascontiguousarray(array)
        acc: dict = {
            "bufferView": self.view(a.tobytes(), target),
            "componentType": _COMPONENT_TYPES[a.dtype],
            "count": int(a.shape[0]),
            "type": kind,
        }
        if normalized:
            acc["normalized"] = True
        if minmax:  # column by column: a reduction along axis 0 of (N, 3) is several times slower
            cols = a.reshape(len(a), -1)
            acc["min"] = [float(cols[:, i].min()) for i in range(cols.shape[1])]
            acc["max"] = [float(cols[:, i].max()) for i in range(cols.shape[1])]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def indices(self, idx: np.ndarray, n_vertices: int) -> int:
        """An index accessor, uint16 where the vertex count allows it."""
        # 65535 is the uint16 primitive-restart value, so it may not be used as an index.
        dtype = np.uint16 if n_vertices <= 65535 else np.uint32
        return self.accessor(idx.reshape(-1).astype(dtype), kind="SCALAR", target=ELEMENT_ARRAY_BUFFER)


def matrix_list(M) -> list[float] | None:
    """A node matrix as glTF's column-major list, or None for the identity (omitted from the file)."""
    M = np.asarray(M, dtype=float)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ValueError(f"node matrix must be a finite 4x4, got shape {M.shape}")
    if not np.allclose(M[3], (0, 0, 0, 1)):
        raise ValueError("node matrix must be affine (last row 0, 0, 0, 1)")
    if np.allclose(M, np.eye(4), atol=0, rtol=0):
        return None
    return [float(v) for v in M.T.reshape(-1)]


def pack_glb(gltf: dict, parts: list[bytes]) -> bytes:
    """The GLB file: 12-byte header, JSON chunk (space-padded), BIN chunk of *parts* (zero-padded)."""
    js = json.dumps(gltf, separators=(",", ":"), allow_nan=False).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    chunks = [struct.pack("<II", len(js), CHUNK_JSON), js]
    length = 12 + 8 + len(js)
    n_bin = sum(len(p) for p in parts)
    if n_bin:
        pad = (-n_bin) % 4
        chunks += [struct.pack("<II", n_bin + pad, CHUNK_BIN), *parts, b"\0" * pad]
        length += 8 + n_bin + pad
    return b"".join([struct.pack("<III", GLB_MAGIC, 2, length), *chunks])


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """Split GLB bytes into the JSON document and binary chunk (ValueError if not a GLB 2.0 container)."""
    data = bytes(data)
    if len(data) < 20:
        raise ValueError("not a GLB: too short")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2 or length != len(data):
        raise ValueError("not a GLB 2.0 file (bad header)")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    if jtype != CHUNK_JSON:
        raise ValueError("GLB: first chunk is not JSON")
    gltf = json.loads(data[20 : 20 + jlen])
    off = 20 + jlen
    bin_data = b""
    if off < len(data):
        blen, btype = struct.unpack_from("<II", data, off)
        if btype != CHUNK_BIN:
            raise ValueError("GLB: second chunk is not BIN")
        bin_data = data[off + 8 : off + 8 + blen]
    return gltf, bin_data


def accessor_array(gltf: dict, bin_data: bytes, index: int) -> np.ndarray:
    """Decode accessor *index* of a GLB read with :func:`read_glb` as a numpy array."""
    acc = gltf["accessors"][index]
    view = gltf["bufferViews"][acc["bufferView"]]
    width = _WIDTHS[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    dtype = _DTYPES[acc["componentType"]]
    a = np.frombuffer(bin_data, dtype=dtype, count=int(acc["count"]) * width, offset=int(start))
    return a.reshape(acc["count"], width) if width > 1 else a
