"""Logging set-up shared by the CLI and the flows (quiet by default)."""

from __future__ import annotations

import logging

LOGGER_NAME = "ralpmr"


def get_logger(name: str | None = None) -> logging.Logger:
    """Return the package logger or one of its children (``ralpmr.<name>``)."""
    return logging.getLogger(LOGGER_NAME if not name else f"{LOGGER_NAME}.{name}")


def configure(verbosity: int = 0) -> None:
    """Configure console logging: 0 → warnings, 1 → info, 2+ → debug."""
    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logger = logging.getLogger(LOGGER_NAME)
    logger.setLevel(level)
    if not any(getattr(h, "_ralpmr", False) for h in logger.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("ralpmr: %(levelname)s: %(message)s"))
        handler._ralpmr = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
    logger.propagate = False
