"""Prefect flows over the ralpmr library (installed as the package ``ralpmr_flows``).

- ``preop``     — fit the pre-op models of a case (cached by the content hash of its MRI inputs)
- ``calibrate`` — Zhang calibration of the stereo endoscope from checkerboard views
- ``capture``   — reconstruct → register → scene for one stereo pair
- ``reprocess`` — re-run registration + scenes for many captures (Dask task runner)
- ``train-tooltips`` — train and score the tool-tip projection models

Every flow is thin: the work is done by library functions that run without Prefect.
"""
