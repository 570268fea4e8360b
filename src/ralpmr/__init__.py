"""ralpmr: mixed-reality planning pipeline for robot-assisted laparoscopic radical prostatectomy.

Stages (one sub-package each):

- :mod:`ralpmr.io` – DICOM/RTSTRUCT/NIfTI, calibration files, PLY, atomic writes
- :mod:`ralpmr.phantom` – digital phantom with exact ground truth
- :mod:`ralpmr.shape` – hybrid Extended-Superquadric + RBF models, Poisson meshing
- :mod:`ralpmr.stereo` – checkerboard calibration and stereo surface reconstruction
- :mod:`ralpmr.register` – fuzzy-correspondence and point-based registration
- :mod:`ralpmr.scene` – glTF 2.0 scenes, overlays, reports
- :mod:`ralpmr.tooltips` – markerless tool-tip projection

Units are millimetres; frames are DICOM patient LPS for MRI and OpenCV camera
frames for the endoscope (see ``docs/coordinates.md``).
"""

__version__ = "0.1.0"

from .errors import RalpmrError  # noqa: E402,F401
