"""Prefect flows over the ralpmr library (installed as the package ``ralpmr_flows``).

- ``preop``     — fit the pre-op models of a case (cached by the content hash of its MRI inputs)
- ``calibrate`` — Zhang calibration of the stereo endoscope from checkerboard views
- ``capture``   — reconstruct → register → scene for one stereo pair
- ``reprocess`` — re-run registration + scenes for many captures (Dask task runner)
- ``train-tooltips`` — train and score the tool-tip projection models

Every flow is thin: the work is done by library functions that run without Prefect.
"""

import os as _os

# Running a flow without a server starts an ephemeral one; on a busy 2-core machine that
# takes longer than Prefect's default 20 s wait.
_os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
_os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
_os.environ.setdefault("PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT", "false")

from ._input_errors import quiet_bad_input_tracebacks as _quiet_bad_input_tracebacks  # noqa: E402

_quiet_bad_input_tracebacks()
