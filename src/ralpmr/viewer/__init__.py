"""The mixed-reality viewer: every case's scenes in a browser and a headset.

:func:`ralpmr.viewer.app.create_app` builds the ASGI app (static single-page
viewer + JSON API over a cases folder) that ``ralpmr view`` runs and
``ralpmr serve`` mounts.  three.js and the WebXR emulator come from npm
(``web/package.json``, installed by ``scripts/install.sh``) and are served
locally: nothing is fetched from the internet at run time.
"""

#: Default port of ``ralpmr view`` (Prefect's UI is on 4200).
DEFAULT_PORT = 4280
