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

    def __init__(self, rng: np.random.Generator, scales_mm=(5.0, 1.5, 0.5, 0.2), gains=(0.32, 0.28, 0.24, 0.16)):
        from scipy.spatial.transform import Rotation

        self.scales = tuple(float(s) for s in scales_mm)
        self.gains = np.asarray(gains, float) / np.sum(gains)
        self.tables = [rng.random((LATTICE, LATTICE, LATTICE)).astype(np.float32) for _ in self.scales]
        self.rotations = [Rotation.random(random_state=int(rng.integers(2**31))).as_matrix() for _ in self.scales]
        self.offsets = [rng.uniform(0, LATTICE, 3) for _ in self.scales]

    def octave(self, k: int, points: np.ndarray) -> np.ndarray:
        """One octave of value noise (quintic-faded trilinear lattice interpolation), float32."""
        M = (self.rotations[k] / self.scales[k]).astype(np.float32)
        o = self.offsets[k].astype(np.float32)
        # Contiguous 1-D arrays per axis: several times faster than strided (N, 3) columns.
        px, py, pz = (np.ascontiguousarray(points[:, c], dtype=np.float32) for c in range(3))
        flat = self.tables[k].ravel()
        corners, fades = [], []
        for a in range(3):
            q = px * M[a, 0] + py * M[a, 1] + pz * M[a, 2] + o[a]
            i = np.floor(q)
            f = q - i
            fades.append(f * f * f * (f * (f * 6 - 15) + 10))
            i0 = i.astype(np.int32) & (LATTICE - 1)
            corners.append((i0, (i0 + 1) & (LATTICE - 1)))
        (x0, x1), (y0, y1), (z0, z1) = corners
        x0, x1 = x0 * (LATTICE * LATTICE), x1 * (LATTICE * LATTICE)
        y0, y1 = y0 * LATTICE, y1 * LATTICE
        fx, fy, fz = fades

        def lerp(a, b, t):
            return a + (b - a) * t

        def at(i):
            return np.take(flat, i)

        xy00, xy10, xy01, xy11 = x0 + y0, x1 + y0, x0 + y1, x1 + y1
        c0 = lerp(lerp(at(xy00 + z0), at(xy10 + z0), fx), lerp(at(xy01 + z0), at(xy11 + z0), fx), fy)
        c1 = lerp(lerp(at(xy00 + z1), at(xy10 + z1), fx), lerp(at(xy01 + z1), at(xy11 + z1), fx), fy)
        return lerp(c0, c1, fz)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        out = np.zeros(len(points), dtype=np.float32)
        for k, g in enumerate(self.gains):
            out += g * self.octave(k, points)
        return out


class TissueTexture:
    """Albedo modulation and a vessel pattern for rendering, both solid functions of position."""

    def __init__(self, rng: np.random.Generator):
        self.mottle = SolidNoise(rng)
        self.vessels = SolidNoise(rng, scales_mm=(4.0,), gains=(1.0,))

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(mottle, vessel)`` per point: mottle in [0, 1] around 0.5; vessel weight in [0, 1]."""
        m = self.mottle(points)
        v = self.vessels(points)
        # Thin bright-red lines where the noise crosses its median (a ridge), like capillaries.
        vessel = np.clip(1.0 - np.abs(v - 0.5) / 0.03, 0.0, 1.0) ** 2
        return m, vessel
