"""Stereo endoscope: calibration (Zhang) and surface reconstruction (SGBM → points → mesh).

Public entry points:

- :func:`ralpmr.stereo.calibrate.calibrate_stereo_views` (board views found by
  :func:`~ralpmr.stereo.calibrate.detect_board_views`)
- :func:`ralpmr.stereo.reconstruct.reconstruct_stereo`

Both work on images in memory.  Reading the files is :mod:`ralpmr.io.images`
(:func:`~ralpmr.io.images.load_stereo_pair`); the calibration job (a folder of views in,
``calibration.json`` out) is :mod:`ralpmr.pipeline.calibrate`, and writing a reconstruction
is :func:`ralpmr.pipeline.write.write_reconstruction`.

Submodules are imported lazily so that ``import ralpmr.stereo`` stays cheap.
"""

from __future__ import annotations

__all__ = [
    "calibrate_stereo_views",
    "reconstruct_stereo",
    "Reconstruction",
    "ReconstructionParams",
]


def __getattr__(name):
    if name == "calibrate_stereo_views":
        from .calibrate import calibrate_stereo_views

        return calibrate_stereo_views
    if name in {"reconstruct_stereo", "Reconstruction", "ReconstructionParams"}:
        from . import reconstruct

        return getattr(reconstruct, name)
    raise AttributeError(name)
