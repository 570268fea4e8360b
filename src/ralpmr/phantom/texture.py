"""Solid (3D) procedural tissue texture.

The texture is a function of the 3D surface point in patient coordinates, so the
left and right views see the same pattern at the same place — as real tissue —
which is what stereo matching relies on.  Value noise on a periodic random lattice
with quintic interpolation, summed over octaves, each octave in a randomly rotated
frame so the lattice never shows.
"""

from __future__ import annotations

import numpy as np

LATTICE = 64


class SolidNoise:
    """Fractal value noise ``n(p) in [0, 1]`` for points ``p`` (N, 3) in mm."""

    def __init__(self, rng: np.random.Generator, scales_mm=(6.0, 2.0, 0.7, 0.25), gains=(0.45, 0.28, 0.17, 0.10)):
        from scipy.spatial.transform import Rotation

        self.scales = tuple(float(s) for s in scales_mm)
        self.gains = np.asarray(gains, float) / np.sum(gains)
        self.tables = [rng.random((LATTICE, LATTICE, LATTICE)).astype(np.float32) for _ in self.scales]
        self.rotations = [Rotation.random(random_state=int(rng.integers(2**31))).as_matrix() for _ in self.scales]
        self.offsets = [rng.uniform(0, LATTICE, 3) for _ in self.scales]

    @staticmethod
    def _value_noise(table: np.ndarray, q: np.ndarray) -> np.ndarray:
        i = np.floor(q).astype(np.int64)
        f = (q - i).astype(np.float32)
        f = f * f * f * (f * (f * 6 - 15) + 10)
        i &= LATTICE - 1
        j = (i + 1) & (LATTICE - 1)
        x0, y0, z0 = i[:, 0], i[:, 1], i[:, 2]
        x1, y1, z1 = j[:, 0], j[:, 1], j[:, 2]
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        c00 = table[x0, y0, z0] * (1 - fx) + table[x1, y0, z0] * fx
        c10 = table[x0, y1, z0] * (1 - fx) + table[x1, y1, z0] * fx
        c01 = table[x0, y0, z1] * (1 - fx) + table[x1, y0, z1] * fx
        c11 = table[x0, y1, z1] * (1 - fx) + table[x1, y1, z1] * fx
        c0 = c00 * (1 - fy) + c10 * fy
        c1 = c01 * (1 - fy) + c11 * fy
        return c0 * (1 - fz) + c1 * fz

    def octave(self, k: int, points: np.ndarray) -> np.ndarray:
        q = (np.asarray(points, float) @ self.rotations[k].T) / self.scales[k] + self.offsets[k]
        return self._value_noise(self.tables[k], q)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        out = np.zeros(len(points), dtype=np.float32)
        for k, g in enumerate(self.gains):
            out += g * self.octave(k, points)
        return out


class TissueTexture:
    """Albedo modulation and a vessel pattern for rendering, both solid functions of position."""

    def __init__(self, rng: np.random.Generator):
        self.mottle = SolidNoise(rng)
        self.vessels = SolidNoise(rng, scales_mm=(5.0, 1.6), gains=(0.7, 0.3))

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(mottle, vessel)`` per point: mottle in [0, 1] around 0.5; vessel weight in [0, 1]."""
        m = self.mottle(points)
        v = self.vessels(points)
        # Thin bright-red lines where the noise crosses its median (a ridge), like capillaries.
        vessel = np.clip(1.0 - np.abs(v - 0.5) / 0.035, 0.0, 1.0) ** 2
        return m, vessel
