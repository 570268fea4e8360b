"""Deterministic train/test splits of a tool-tip recording, by frame.

Every method is scored on the same frames: a split depends only on the number
of frames (and the frame rate), never on the labels or the method.

``random``
    The paper's protocol: a random 80/20 split over frames (fixed seed 42).
    Neighbouring frames at 10 Hz are near-duplicates, so this flatters models
    that memorise the trajectory.
``blocked`` (default)
    Consecutive 10 s blocks of frames; every fifth block (the 5th, 10th, 15th,
    ...) is held out.  Tests generalisation to other parts of the workspace.
``tail``
    The last 20 % of the frames in time: extrapolation to poses never seen.
"""

from __future__ import annotations

import numpy as np

from ..errors import RalpmrError

SPLITS = ("random", "blocked", "tail")
DEFAULT_SPLIT = "blocked"
RANDOM_SEED = 42
TEST_FRACTION = 0.2
BLOCK_S = 10.0
BLOCK_PERIOD = 5


def held_out_mask(n_frames: int, split: str = DEFAULT_SPLIT, frame_rate_hz: float = 10.0) -> np.ndarray:
    """Boolean mask over frames: ``True`` for the held-out (test) frames.

    Parameters
    ----------
    n_frames : int
    split : {"random", "blocked", "tail"}
    frame_rate_hz : float
        Used by ``blocked`` to turn 10 s into frames.
    """
    n = int(n_frames)
    if split not in SPLITS:
        raise RalpmrError(f"unknown split {split!r} (choose from {', '.join(SPLITS)})")
    frames = np.arange(n)
    if split == "random":
        test = np.zeros(n, dtype=bool)
        test[np.random.default_rng(RANDOM_SEED).permutation(n)[: int(round(TEST_FRACTION * n))]] = True
        return test
    if split == "blocked":
        block = frames // max(1, int(round(BLOCK_S * frame_rate_hz)))
        return block % BLOCK_PERIOD == BLOCK_PERIOD - 1
    return frames >= n - int(round(TEST_FRACTION * n))


def split_frames(n_frames: int, split: str = DEFAULT_SPLIT, frame_rate_hz: float = 10.0):
    """``(train_frames, test_frames)`` index arrays, each in time order."""
    test = held_out_mask(n_frames, split, frame_rate_hz)
    return np.flatnonzero(~test), np.flatnonzero(test)


def frames_seen_in_training(n_frames: int, trained_on: str, test_split: str) -> tuple[int, int]:
    """``(seen, n_test)``: how many of *test_split*'s test frames a model trained on *trained_on* was fitted to.

    *trained_on* is a split name, or ``"all"`` for a model trained on every frame.  Scoring a model on
    frames it was trained on flatters it (a ``random``-split model on the ``blocked`` test frames: 2.9
    against 5.1 px), so ``ralpmr tooltips evaluate`` warns when this is not zero.
    """
    _, test = split_frames(n_frames, test_split)
    if trained_on == "all":
        return len(test), len(test)
    train, _ = split_frames(n_frames, trained_on)
    return int(np.isin(test, train).sum()), len(test)
