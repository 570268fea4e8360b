"""Digital phantom with exact ground truth: a complete RALP case (MRI DICOM + RTSTRUCT,
stereo calibration views, an intra-op stereo capture) rendered from analytic anatomy.

See ``docs/phantom.md``.  Entry point: :func:`make_phantom`.
"""

from .make import make_phantom

__all__ = ["make_phantom"]
