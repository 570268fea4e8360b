""":class:`SceneBuilder`: nodes, meshes, wireframes, textured meshes, point clouds and cameras -> one GLB.

Meshes stay arrays until :meth:`SceneBuilder.to_glb`, which decimates them to the triangle budget.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from .. import __version__
from ..log import get_logger
from . import glb
from ._encode import UNLIT, Document, GlbSummary, MeshRecord, encode_primitive
from .checks import as_faces, as_vertices, rgba, sanitize_extras
from .decimate import allocate_triangle_budget, cluster_decimate
from .images import image_mime

log = get_logger(__name__)

__all__ = ["SceneBuilder", "GlbSummary", "DEFAULT_MAX_TRIANGLES"]

#: The paper's scene budget (125,000 polygons keeps VR at 90 fps).
DEFAULT_MAX_TRIANGLES = 125_000


class SceneBuilder:
    """Build a glTF 2.0 scene and encode it as a self-contained GLB.

    Parameters
    ----------
    extras : dict, optional
        Stored as the scene's ``extras`` (case id, capture id, time, software
        version, ...).  Keys that look patient-identifying are dropped
        (:func:`~ralpmr.scene.checks.sanitize_extras`).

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
        self._meshes: dict[int, MeshRecord] = {}
        self._cameras: list[dict] = []
        self._texture_bytes: dict[int, tuple[bytes, str]] = {}
        self._prepared: tuple[tuple, Document, GlbSummary, dict[int, int | None]] | None = None
        self.last_summary: GlbSummary | None = None

    # ---- nodes

    def add_node(self, name: str, matrix=None, parent: int | None = None, *, extras: dict | None = None) -> int:
        """Add an empty node (*matrix*: row-major 4x4, child frame -> parent frame); returns its id."""
        if parent is not None and not (0 <= parent < len(self._nodes)):
            raise ValueError(f"node {name!r}: unknown parent id {parent}")
        self._nodes.append({"name": str(name), "children": [], "_parent": parent})
        nid = len(self._nodes) - 1
        if matrix is not None:
            self.set_node_matrix(nid, matrix)
        if extras:
            self.set_node_extras(nid, extras)
        if parent is not None:
            self._nodes[parent]["children"].append(nid)
        return nid

    def set_node_extras(self, node_id: int, extras: dict) -> None:
        """Merge *extras* (sanitised) into node *node_id*'s ``extras``."""
        node = self._nodes[node_id]
        node["extras"] = {**node.get("extras", {}), **sanitize_extras(dict(extras))}

    def set_node_matrix(self, node_id: int, matrix) -> None:
        """Set (or, with the identity, remove) node *node_id*'s matrix; encoded meshes stay valid."""
        node = self._nodes[node_id]
        m = glb.matrix_list(matrix)
        if m is None:
            node.pop("matrix", None)
        else:
            node["matrix"] = m

    def update_extras(self, extras: dict) -> None:
        """Merge *extras* (sanitised) into the scene's ``extras``."""
        self.extras.update(sanitize_extras(dict(extras)))

    def node_id(self, name: str) -> int:
        """Id of the first node called *name* (KeyError if none)."""
        for i, n in enumerate(self._nodes):
            if n["name"] == name:
                return i
        raise KeyError(name)

    def add_camera(self, name: str, yfov_rad: float, aspect_ratio: float, *, znear: float, zfar: float) -> int:
        """Add a top-level perspective glTF camera node (looks down its local -Z, +Y up; units of its frame)."""
        cam = {"yfov": float(yfov_rad), "znear": float(znear), "aspectRatio": float(aspect_ratio), "zfar": float(zfar)}
        self._cameras.append({"type": "perspective", "name": str(name), "perspective": cam})
        nid = self.add_node(name)
        self._nodes[nid]["camera"] = len(self._cameras) - 1
        return nid

    def _attach(self, name: str, record: MeshRecord, parent: int | None) -> int:
        nid = self.add_node(name, parent=parent)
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
        fixed_resolution: bool = False,
    ) -> int:
        """Add a triangle mesh with a PBR material (or its edges as LINES); returns the node id.

        Parameters
        ----------
        name : str
            Node and mesh name.
        vertices, faces : (N, 3) array, (M, 3) integer array
        color_rgba : RGB or RGBA in 0..1
            Alpha < 1 gives ``alphaMode: BLEND`` and a double-sided material.
        wireframe : bool
            Write the mesh's unique edges as an unlit LINES primitive instead of triangles.
        parent : int, optional
        normals : (N, 3) array, optional
            Vertex normals; computed (area-weighted) when omitted.
        metallic, roughness : float
        emissive : RGB in 0..1, optional
            Makes a structure glow regardless of lighting.
        fixed_resolution : bool
            Already at display resolution: counted against the budget but never decimated.
        """
        V = as_vertices(vertices, name)
        F = as_faces(faces, len(V), name)
        N = None
        if normals is not None and not wireframe:
            N = np.asarray(normals, dtype=float)
            if N.shape != V.shape:
                raise ValueError(f"{name}: normals must have the shape of vertices {V.shape}, got {N.shape}")
        rec = MeshRecord(
            kind="lines" if wireframe else "triangles",
            name=str(name),
            vertices=V,
            faces=F,
            color=rgba(color_rgba, name),
            normals=N,
            metallic=float(metallic),
            roughness=float(roughness),
            emissive=None if emissive is None else tuple(float(v) for v in emissive),
            fixed_resolution=bool(fixed_resolution),
        )
        return self._attach(name, rec, parent)

    def add_textured_mesh(self, name: str, vertices, faces, uv, image_rgb, *, parent: int | None = None) -> int:
        """Add a mesh textured with an image (embedded in the GLB), unlit (``KHR_materials_unlit``).

        Parameters
        ----------
        name : str
        vertices, faces : (N, 3) array, (M, 3) integer array
        uv : (N, 2) array
            Texture coordinates in glTF's convention: ``(0, 0)`` is the
            top-left corner of the image, ``(1, 1)`` the bottom-right (pixel
            column ``x`` has ``u = (x + 0.5) / width``).
        image_rgb : (H, W, 3) uint8 array, or PNG/JPEG bytes
            The texture, an array encoded as PNG; encoded bytes (the capture's ``left.png``
            read from disk) are embedded as they are, which saves the encoding.
        parent : int, optional
        """
        V = as_vertices(vertices, name)
        F = as_faces(faces, len(V), name)
        UV = np.asarray(uv, dtype=float)
        if UV.shape != (len(V), 2) or not np.all(np.isfinite(UV)):
            raise ValueError(f"{name}: uv must be finite (N, 2) with N = {len(V)}, got shape {UV.shape}")
        img: np.ndarray | bytes
        if isinstance(image_rgb, (bytes, bytearray, memoryview)):
            img = bytes(image_rgb)
            image_mime(img)  # fail now, not at write time
        else:
            img = np.asarray(image_rgb)
            if img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1:
                raise ValueError(f"{name}: texture image must be (H, W, 3), got shape {img.shape}")
        rec = MeshRecord(kind="textured", name=str(name), vertices=V, faces=F, uv=UV, image=img)
        return self._attach(name, rec, parent)

    def add_points(self, name: str, vertices, colors=None, parent: int | None = None) -> int:
        """Add a point cloud (POINTS primitive); *colors* ``(N, 3|4)`` in 0..1 or 0..255 (uint8)."""
        V = as_vertices(vertices, name)
        C = None
        if colors is not None:
            C = np.asarray(colors)
            if C.ndim != 2 or C.shape[0] != len(V) or C.shape[1] not in (3, 4):
                raise ValueError(f"{name}: colors must be (N, 3) or (N, 4), got shape {C.shape}")
            if C.dtype != np.uint8:
                C = np.clip(np.round(np.asarray(C, dtype=float) * 255.0), 0, 255).astype(np.uint8)
            if C.shape[1] == 3:
                C = np.concatenate([C, np.full((len(C), 1), 255, np.uint8)], axis=1)
        rec = MeshRecord(kind="points", name=str(name), vertices=V, colors=C)
        return self._attach(name, rec, parent)

    # ---- budget

    def triangle_counts(self) -> dict[int, int]:
        """Triangles per mesh node counted against the budget (the triangles a viewer rasterises: no lines, points)."""
        return {nid: r.n_triangles for nid, r in self._meshes.items() if r.kind in ("triangles", "textured")}

    def _decimated_records(self, max_triangles: int | None) -> tuple[dict[int, MeshRecord], dict]:
        """The records decimated to the budget, which the fixed-resolution meshes take their share of first."""
        counts = self.triangle_counts()
        out = dict(self._meshes)
        if max_triangles is None or sum(counts.values()) <= max_triangles:
            return out, {}
        fixed = {nid for nid in counts if self._meshes[nid].fixed_resolution}
        left = int(max_triangles) - sum(counts[nid] for nid in fixed)
        if left < 0:  # the fixed meshes alone are over budget: everything shares it
            fixed, left = set(), int(max_triangles)
        free = {str(nid): n for nid, n in counts.items() if nid not in fixed}
        report = {}
        for key, target in allocate_triangle_budget(free, left).items():
            r = self._meshes[int(key)]
            if target >= r.n_triangles:
                continue
            assert r.faces is not None
            V, F, kept = cluster_decimate(r.vertices, r.faces, target)  # original vertices: uv and normals carry over
            new = replace(r, vertices=V, faces=F)
            if r.uv is not None:
                new.uv = r.uv[kept]
            if r.normals is not None:
                new.normals = r.normals[kept]
            out[int(key)] = new
            report[r.name] = (r.n_triangles, len(F))
        return out, report

    # ---- encoding

    def prepare(self, max_triangles: int | None = DEFAULT_MAX_TRIANGLES) -> None:
        """Encode the meshes added so far: :meth:`to_glb` then encodes only those added later.

        Matrices and extras may change afterwards (a capture sets its pose so); a triangle mesh
        added later changes the budget's shares, and :meth:`to_glb` encodes everything again.
        The bytes are the same as without :meth:`prepare`.
        """
        self._prepared = None
        doc, summary, meshes = self._encoded_meshes(max_triangles)
        self._prepared = (self._budget_key(max_triangles), doc, summary, meshes)

    def _budget_key(self, max_triangles: int | None) -> tuple:
        return (max_triangles, tuple(self.triangle_counts().items()))

    def _encoded_meshes(self, max_triangles: int | None) -> tuple[Document, GlbSummary, dict]:
        """Every mesh encoded (what :meth:`prepare` encoded reused): ``(document, summary, node -> mesh)``."""
        prepared = self._prepared
        if prepared is not None and prepared[0] == self._budget_key(max_triangles):
            _, done, done_summary, done_meshes = prepared
            doc, meshes = done.copy(), dict(done_meshes)
            summary = replace(done_summary, decimated=dict(done_summary.decimated))
            records = {nid: r for nid, r in self._meshes.items() if nid not in meshes}
        else:
            records, decimated = self._decimated_records(max_triangles)
            doc, summary, meshes = Document(), GlbSummary(decimated=decimated, max_triangles=max_triangles), {}
        for nid, rec in sorted(records.items()):  # node order: the same buffer layout either way
            encoded = encode_primitive(rec, doc, summary, self._texture_bytes)
            if encoded is None:
                log.warning("scene: %s has no geometry left; written as an empty node", rec.name)
                meshes[nid] = None
                continue
            prim, mat = encoded
            doc.used_unlit |= UNLIT in mat.get("extensions", {})
            doc.materials.append(mat)
            prim["material"] = len(doc.materials) - 1
            doc.meshes.append({"name": rec.name, "primitives": [prim]})
            meshes[nid] = len(doc.meshes) - 1
        return doc, summary, meshes

    def to_glb(self, max_triangles: int | None = DEFAULT_MAX_TRIANGLES) -> bytes:
        """Encode the scene as GLB bytes.

        Parameters
        ----------
        max_triangles : int or None
            Triangle budget; meshes are decimated in proportion to their size
            to fit (``None``: no limit).  What was done is in
            :attr:`last_summary` (a :class:`GlbSummary`) and logged.
        """
        t0 = time.perf_counter()
        doc, summary, meshes = self._encoded_meshes(max_triangles)
        nodes_json = []
        for nid, node in enumerate(self._nodes):
            nj = {k: v for k, v in node.items() if not k.startswith("_") and k != "children"}
            if node["children"]:
                nj["children"] = list(node["children"])
            if meshes.get(nid) is not None:
                nj["mesh"] = meshes[nid]
            nodes_json.append(nj)
        gltf = self._gltf_json(nodes_json, doc, summary)
        if doc.buf.length:
            gltf["buffers"] = [{"byteLength": doc.buf.length}]
        data = glb.pack_glb(gltf, doc.buf.parts)
        summary.n_bytes = len(data)
        summary.seconds = time.perf_counter() - t0
        self.last_summary = summary
        (log.info if summary.decimated else log.debug)("scene: %s", summary.describe())
        return data

    def _gltf_json(self, nodes_json: list[dict], doc: Document, summary: GlbSummary) -> dict[str, Any]:
        scene_extras = {**self.extras, "triangles": summary.triangles}
        if summary.max_triangles is not None:
            scene_extras["triangle_budget"] = int(summary.max_triangles)
        if summary.decimated:
            scene_extras["decimated"] = {k: list(v) for k, v in summary.decimated.items()}
        scene: dict[str, Any] = {"name": "ralpmr", "extras": scene_extras}
        roots = [i for i, n in enumerate(self._nodes) if n["_parent"] is None]
        if roots:  # glTF requires non-empty node lists when present
            scene["nodes"] = roots
        gltf: dict[str, Any] = {
            "asset": {"version": "2.0", "generator": f"ralpmr {__version__}"},
            "scene": 0,
            "scenes": [scene],
        }
        arrays = {
            "nodes": nodes_json,
            "cameras": self._cameras,
            "meshes": doc.meshes,
            "materials": doc.materials,
            "textures": doc.textures,
            "images": doc.images,
            "samplers": doc.samplers,
            "accessors": doc.buf.accessors,
            "bufferViews": doc.buf.views,
        }
        gltf.update({key: val for key, val in arrays.items() if val})
        if doc.used_unlit:
            gltf["extensionsUsed"] = [UNLIT]
        return gltf
