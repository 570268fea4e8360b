"""Artifacts the flows publish (keys: lowercase letters, digits, dashes)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np


def artifact_key(*parts: str) -> str:
    """A valid Prefect artifact key from free text, e.g. ``("capture", "Demo_1")`` → ``capture-demo-1``."""
    key = "-".join(re.sub(r"[^a-z0-9]+", "-", p.lower()).strip("-") for p in parts if p)
    return key[:100] or "ralpmr"


def _narrowed(img: np.ndarray, max_width: int) -> np.ndarray:
    """*img* scaled down to *max_width* pixels wide (as it is when narrower)."""
    import cv2

    if img.shape[1] <= max_width:
        return img
    height = round(img.shape[0] * (max_width / img.shape[1]))
    return cv2.resize(img, (max_width, height), interpolation=cv2.INTER_AREA)


def image_markdown(png_bytes: bytes, alt: str, max_width: int | None = 640) -> str:
    """Inline image (data-URI PNG, optionally downscaled) for a markdown artifact; renders offline."""
    from ralpmr.scene.plots import markdown_image

    if max_width:
        import cv2

        img = cv2.imdecode(np.frombuffer(png_bytes, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is not None and img.shape[1] > max_width:
            ok, buf = cv2.imencode(".png", _narrowed(img, max_width), [cv2.IMWRITE_PNG_COMPRESSION, 6])
            if ok:
                png_bytes = buf.tobytes()
    return markdown_image(png_bytes, alt)


def photo_markdown(path: Path, alt: str, max_width: int = 640, quality: int = 85) -> str:
    """Inline JPEG thumbnail of a photo-like image (an overlay) for a markdown artifact.

    A 640-pixel PNG of an endoscope image is ~0.6 MB of base64 and ~0.1 s to make; a JPEG is a
    tenth of that, and the artifact is for looking at (the capture folder keeps the PNG).
    """
    import base64

    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return f"_{alt}: {Path(path).name} not readable_"
    ok, buf = cv2.imencode(".jpg", _narrowed(img, max_width), [cv2.IMWRITE_JPEG_QUALITY, quality])
    alt = str(alt).replace("[", "(").replace("]", ")")
    return f"![{alt}](data:image/jpeg;base64,{base64.b64encode(buf.tobytes()).decode()})"


def markdown_table(rows: list[dict], columns: list[str] | None = None, fmt: str = "{:.3f}") -> str:
    if not rows:
        return "_none_"
    columns = columns or list(rows[0])

    def cell(v):
        if isinstance(v, float):
            return fmt.format(v)
        return "" if v is None else str(v)

    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    out += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(out)


def _viewer_base() -> str:
    """``RALPMR_VIEWER_URL`` (``ralpmr serve`` sets it to where it mounts the viewer), else ``ralpmr view``'s port."""
    import os

    from ralpmr.viewer import DEFAULT_PORT

    return os.environ.get("RALPMR_VIEWER_URL", f"http://127.0.0.1:{DEFAULT_PORT}").rstrip("/")


def _case_path(case: str | Path, capture_id: str | None) -> str:
    from urllib.parse import quote

    path = f"cases/{quote(Path(case).name, safe='')}"
    return path + (f"/captures/{quote(capture_id, safe='')}" if capture_id else "")


def viewer_url(case: str | Path, capture_id: str | None = None) -> str:
    """The viewer page of a case (its planning scene) or of one capture."""
    return f"{_viewer_base()}/{_case_path(case, capture_id)}"


def live_url(case: str | Path) -> str:
    """The viewer page that shows a case's newest capture and opens each new one as it is written."""
    return f"{_viewer_base()}/{_case_path(case, None)}/live"


def scene_url(case: str | Path, capture_id: str | None = None) -> str:
    """Where the viewer serves a case's planning ``scene.glb`` (or one capture's), for a download link.

    A ``file://`` link is no link in the UI: the Prefect UI drops it (an empty ``href``) and a browser
    refuses ``file:`` from an ``http:`` page anyway.
    """
    where = _case_path(case, capture_id) + ("" if capture_id else "/preop")
    return f"{_viewer_base()}/api/{where}/scene.glb"


def publish_scene_links(kind: str, case: str | Path, capture_id: str | None, viewer_text: str) -> None:
    """The ``<kind>-scene`` and ``<kind>-viewer`` link artifacts: the planning scene (or a capture's) and its page."""
    from prefect.artifacts import create_link_artifact

    name = Path(case).name
    scene_key, viewer_key = artifact_key(f"{kind}-scene", name), artifact_key(f"{kind}-viewer", name)
    create_link_artifact(link=scene_url(case, capture_id), link_text="scene.glb", key=scene_key)
    create_link_artifact(link=viewer_url(case, capture_id), link_text=viewer_text, key=viewer_key)
