"""Stereo endoscope: calibration (Zhang) and surface reconstruction (SGBM → points → mesh).

Public entry points:

- :func:`ralpmr.stereo.calibrate.calibrate_stereo_from_folder`
- :func:`ralpmr.stereo.reconstruct.reconstruct_stereo` (reading the images is
  :func:`ralpmr.io.images.load_stereo_pair`; writing a reconstruction is the pipeline's: :func:`ralpmr.pipeline.write.write_reconstruction`)

Submodules are imported lazily so that ``import ralpmr.stereo`` stays cheap.
"""

from __future__ import annotations

__all__ = [
    "calibrate_stereo_from_folder",
    "reconstruct_stereo",
    "Reconstruction",
    "ReconstructionParams",
]


def __getattr__(name):
    if name == "calibrate_stereo_from_folder":
        from .calibrate import calibrate_stereo_from_folder

        return calibrate_stereo_from_folder
    if name in {"reconstruct_stereo", "Reconstruction", "ReconstructionParams"}:
        from . import reconstruct

        return getattr(reconstruct, name)
    raise AttributeError(name)
