"""One scene mesh record as a glTF primitive and its material (for :class:`~ralpmr.scene.builder.SceneBuilder`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..geometry import unit_rows, vertex_normals
from . import glb
from .decimate import clean_mesh, unique_edges
from .images import encode_texture

UNLIT = "KHR_materials_unlit"


@dataclass
class MeshRecord:
    kind: str  # "triangles" | "lines" | "textured" | "points"
    name: str
    vertices: np.ndarray
    faces: np.ndarray | None = None
    color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    normals: np.ndarray | None = None
    uv: np.ndarray | None = None
    image: np.ndarray | bytes | None = None
    colors: np.ndarray | None = None
    metallic: float = 0.0
    roughness: float = 0.6
    emissive: tuple[float, ...] | None = None
    fixed_resolution: bool = False

    @property
    def n_triangles(self) -> int:
        return 0 if self.faces is None else len(self.faces)


@dataclass
class GlbSummary:
    """What :meth:`SceneBuilder.to_glb` wrote: sizes, counts, and the budget's decimations."""

    n_bytes: int = 0
    triangles: int = 0  # in TRIANGLES primitives
    lines: int = 0
    points: int = 0
    decimated: dict[str, tuple[int, int]] = field(default_factory=dict)  # name -> (faces before, after)
    max_triangles: int | None = None  # the budget applied
    seconds: float = 0.0  # encoding time

    def describe(self) -> str:
        """One line for logs and reports."""
        s = f"{self.triangles} triangles, {self.lines} lines, {self.points} points, {self.n_bytes / 1e6:.1f} MB"
        if self.decimated:
            parts = ", ".join(f"{k} {a}->{b}" for k, (a, b) in self.decimated.items())
            s += f"; decimated to fit {self.max_triangles} triangles: {parts}"
        return s


@dataclass
class Document:
    """The glTF arrays being filled while the nodes are encoded."""

    buf: glb.GlbBuffer = field(default_factory=glb.GlbBuffer)
    materials: list[dict] = field(default_factory=list)
    meshes: list[dict] = field(default_factory=list)
    textures: list[dict] = field(default_factory=list)
    images: list[dict] = field(default_factory=list)
    samplers: list[dict] = field(default_factory=list)
    used_unlit: bool = False

    def copy(self) -> Document:
        """A copy to append to (the arrays' items, never changed once appended, are shared)."""
        lists = {k: list(getattr(self, k)) for k in ("materials", "meshes", "textures", "images", "samplers")}
        return Document(buf=self.buf.copy(), used_unlit=self.used_unlit, **lists)


def _unlit_material(name: str, extra_pbr: dict | None = None) -> dict:
    pbr = {"metallicFactor": 0.0, "roughnessFactor": 1.0, **(extra_pbr or {})}
    return {"name": name, "pbrMetallicRoughness": pbr, "extensions": {UNLIT: {}}}


def encode_primitive(
    rec: MeshRecord, doc: Document, summary: GlbSummary, texture_bytes: dict
) -> tuple[dict, dict] | None:
    """The primitive and material of one mesh record, or None when it has no geometry."""
    if rec.kind == "points":
        if len(rec.vertices) == 0:
            return None
        P = rec.vertices.astype(np.float32)
        attrs = {"POSITION": doc.buf.accessor(P, kind="VEC3", target=glb.ARRAY_BUFFER, minmax=True)}
        if rec.colors is not None:
            attrs["COLOR_0"] = doc.buf.accessor(rec.colors, kind="VEC4", target=glb.ARRAY_BUFFER, normalized=True)
        summary.points += len(P)
        mat = _unlit_material(rec.name, {"baseColorFactor": [1, 1, 1, 1]})
        return {"attributes": attrs, "mode": glb.MODE_POINTS}, mat
    assert rec.faces is not None
    V, F, kept = clean_mesh(rec.vertices, rec.faces, dedupe=False)
    if len(F) == 0:
        return None
    P = V.astype(np.float32)
    attrs = {"POSITION": doc.buf.accessor(P, kind="VEC3", target=glb.ARRAY_BUFFER, minmax=True)}
    if rec.kind == "lines":
        E = unique_edges(F)
        summary.lines += len(E)
        prim = {"attributes": attrs, "indices": doc.buf.indices(E, len(P)), "mode": glb.MODE_LINES}
        return prim, {**_pbr_material(rec), "extensions": {UNLIT: {}}}
    summary.triangles += len(F)
    if rec.kind == "textured":
        assert rec.uv is not None
        uv = rec.uv[kept].astype(np.float32)
        attrs["TEXCOORD_0"] = doc.buf.accessor(uv, kind="VEC2", target=glb.ARRAY_BUFFER)
    else:
        N = rec.normals[kept] if rec.normals is not None else vertex_normals(V, F)
        attrs["NORMAL"] = doc.buf.accessor(unit_rows(N).astype(np.float32), kind="VEC3", target=glb.ARRAY_BUFFER)
    prim = {"attributes": attrs, "indices": doc.buf.indices(F, len(P)), "mode": glb.MODE_TRIANGLES}
    # The texture's image goes into the buffer after the indices.
    return prim, _texture_material(rec, doc, texture_bytes) if rec.kind == "textured" else _pbr_material(rec)


def _pbr_material(rec: MeshRecord) -> dict[str, Any]:
    r, g, b, a = rec.color
    pbr = {"baseColorFactor": [r, g, b, a], "metallicFactor": rec.metallic, "roughnessFactor": rec.roughness}
    mat: dict[str, Any] = {"name": rec.name, "pbrMetallicRoughness": pbr}
    if a < 1.0:
        mat["alphaMode"] = "BLEND"
        mat["doubleSided"] = True
    if rec.emissive is not None:
        mat["emissiveFactor"] = list(rec.emissive)
    return mat


def _texture_material(rec: MeshRecord, doc: Document, texture_bytes: dict) -> dict[str, Any]:
    key = id(rec.image)  # decimated copies share the image object
    if key not in texture_bytes:
        texture_bytes[key] = encode_texture(rec.image)
    data, mime = texture_bytes[key]
    doc.images.append({"name": rec.name, "bufferView": doc.buf.view(data), "mimeType": mime})
    if not doc.samplers:
        doc.samplers.append(
            {"magFilter": glb.LINEAR, "minFilter": glb.LINEAR, "wrapS": glb.CLAMP_TO_EDGE, "wrapT": glb.CLAMP_TO_EDGE}
        )
    doc.textures.append({"sampler": 0, "source": len(doc.images) - 1})
    mat = _unlit_material(rec.name, {"baseColorTexture": {"index": len(doc.textures) - 1}})
    mat["doubleSided"] = True
    return mat
