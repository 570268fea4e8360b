"""Pre-op models for a capture without parsing PLY files: a compact bundle and an in-memory cache.

A capture needs each organ's mesh and the prostate's sampled points and normals.  Parsing them
from ``preop/models/*.ply`` and ``preop/points/*.ply`` every time costs a few hundred
milliseconds; two faster sources stand in front of :func:`ralpmr.pipeline.records.load_preop`:

* ``preop/preop_bundle.npz`` — every array of the pre-op in one uncompressed ``.npz``, written
  atomically the first time a capture loads the case and rewritten whenever ``preop/`` changes.
  It records the signature (paths, sizes, mtimes) of the files it was built from and is used
  only while that signature still matches, so a re-fitted pre-op is never shadowed by a stale
  bundle.
* :class:`PreopCache` — the loaded pre-op kept in memory by a long-lived process (``ralpmr serve``),
  checked against the same signature before each use: a changed ``preop/`` invalidates it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import threading
from pathlib import Path

import numpy as np

from .errors import InputDataError
from .io.npz import NPZ_READ_ERRORS
from .log import get_logger
from .pipeline.records import Preop, load_preop, read_display

log = get_logger("preop-cache")

BUNDLE_NAME = "preop_bundle.npz"
BUNDLE_VERSION = 1


def preop_signature(preop_dir: str | os.PathLike) -> str:
    """Signature of what a capture reads from ``preop/``: ``preop.json``, display meshes, ``models/``, ``points/``.

    Relative path, size and mtime of each file (no file is read), so checking it costs a few
    ``stat`` calls; any rewrite of a model changes it.
    """
    d = Path(preop_dir)
    h = hashlib.sha1()
    files = [d / "preop.json", d / "display_meshes.npz"]
    for sub in ("models", "points"):
        if (d / sub).is_dir():
            files += sorted(p for p in (d / sub).iterdir() if p.suffix == ".ply")
    for p in files:
        try:
            st = p.stat()
        except FileNotFoundError:
            h.update(f"{p.relative_to(d)}\0missing\n".encode())
            continue
        h.update(f"{p.relative_to(d)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _to_arrays(preop: Preop) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {}
    for organ, (v, f) in preop.meshes.items():
        arrays[f"mesh/{organ}/vertices"] = np.asarray(v)
        arrays[f"mesh/{organ}/faces"] = np.asarray(f)
    for organ, p in preop.points.items():
        arrays[f"points/{organ}"] = np.asarray(p)
        arrays[f"normals/{organ}"] = np.asarray(preop.normals[organ])
    return arrays


def bundle_bytes(preop: Preop, signature: str) -> bytes:
    """The ``.npz`` bytes of a loaded pre-op (uncompressed: loading is a memory copy)."""
    buf = io.BytesIO()
    header = json.dumps({"version": BUNDLE_VERSION, "signature": signature, "meta": preop.meta})
    arrays = _to_arrays(preop)
    np.savez(buf, __header__=np.frombuffer(header.encode(), dtype=np.uint8), **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def read_bundle(path: str | os.PathLike, signature: str) -> Preop | None:
    """The pre-op from a bundle whose signature matches *signature*; None when stale or unreadable."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            header = json.loads(bytes(z["__header__"]).decode())
            if header.get("version") != BUNDLE_VERSION or header.get("signature") != signature:
                return None
            meshes, points, normals = {}, {}, {}
            for key in z.files:
                kind, _, rest = key.partition("/")
                if kind == "mesh":
                    organ, _, part = rest.rpartition("/")
                    if part == "vertices":
                        meshes[organ] = (z[key], z[f"mesh/{organ}/faces"])
                elif kind == "points":
                    points[rest] = z[key]
                    normals[rest] = z[f"normals/{rest}"]
    except NPZ_READ_ERRORS:  # damaged (a bad header is a ValueError too): rebuilt from the PLY files
        return None
    if "prostate" not in meshes:
        return None
    return Preop(
        meta=header["meta"],
        meshes=meshes,
        points=points,
        normals=normals,
        preop_dir=p.parent,
        display=read_display(p.parent),
    )


def load_preop_fast(preop_dir: str | os.PathLike, *, write_bundle: bool = True) -> Preop:
    """:func:`ralpmr.pipeline.records.load_preop`, from ``preop_bundle.npz`` when it is current.

    A missing or stale bundle is rebuilt from the PLY files (when *write_bundle*; a read-only
    case is simply read the slow way).  Same return value and errors as ``load_preop``.
    """
    from .io.atomic import atomic_write_bytes

    d = Path(preop_dir)
    sig = preop_signature(d)
    bundle = d / BUNDLE_NAME
    if bundle.is_file():
        preop = read_bundle(bundle, sig)
        if preop is not None:
            return preop
    preop = load_preop(d)
    if write_bundle and preop_signature(d) == sig:  # not re-fitted while we read it
        try:
            atomic_write_bytes(bundle, bundle_bytes(preop, sig))
        except OSError as exc:  # read-only or full: the capture goes on without the bundle
            log.info("could not write %s (%s); the next capture parses the PLY files again", bundle, exc)
    return preop


class PreopCache:
    """Loaded pre-ops kept in memory, keyed by folder, invalidated when ``preop/`` changes.

    Thread-safe; a case is loaded once even when two captures of it ask at the same time.
    """

    def __init__(self):
        self._entries: dict[Path, tuple[str, Preop]] = {}
        self._lock = threading.Lock()
        self._case_locks: dict[Path, threading.Lock] = {}
        self.hits = 0
        self.misses = 0

    def get(self, preop_dir: str | os.PathLike) -> Preop:
        d = Path(preop_dir).resolve()
        with self._lock:
            case_lock = self._case_locks.setdefault(d, threading.Lock())
        with case_lock:
            sig = preop_signature(d)
            entry = self._entries.get(d)
            if entry is not None and entry[0] == sig:
                self.hits += 1
                return entry[1]
            if not (d / "preop.json").is_file():
                self._entries.pop(d, None)
                raise InputDataError("no preop.json: run `ralpmr preop CASE` first", path=d)
            preop = load_preop_fast(d)
            self._entries[d] = (sig, preop)
            self.misses += 1
            return preop

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


#: the process-wide cache ``ralpmr serve`` captures load from
PREOP_CACHE = PreopCache()
