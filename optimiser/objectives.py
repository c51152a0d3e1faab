"""Objectives: the discrete Frechet distance of two curves (the published recurrence), L2 and L-infinity."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def frechet(p: np.ndarray, q: np.ndarray) -> float:
    """Discrete Frechet distance of curves p (n, k) and q (m, k):
    c(i,j) = max(d(p_i,q_j), min(c(i-1,j), c(i-1,j-1), c(i,j-1))), O(n*m)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    n, m = len(p), len(q)
    d = np.sqrt(((p[:, None, :] - q[None, :, :]) ** 2).sum(axis=2))
    c = np.empty((n, m))
    c[0, 0] = d[0, 0]
    for i in range(1, n):
        c[i, 0] = max(c[i - 1, 0], d[i, 0])
    for j in range(1, m):
        c[0, j] = max(c[0, j - 1], d[0, j])
    for i in range(1, n):
        for j in range(1, m):
            c[i, j] = max(d[i, j], min(c[i - 1, j], c[i - 1, j - 1], c[i, j - 1]))
    return float(c[n - 1, m - 1])


def spectrum_curve(wavelengths: Sequence[float], values: Sequence[float], scale: float = 1.0) -> np.ndarray:
    """(wavelength * scale, value) points; scale 1 = nm."""
    return np.column_stack([np.asarray(wavelengths, dtype=float) * scale, np.asarray(values, dtype=float)])


def spectral_distance(kind: str, wavelengths: Sequence[float], a: Sequence[float], b: Sequence[float],
                      scale: float = 1.0) -> float:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if kind == "frechet":
        return frechet(spectrum_curve(wavelengths, a, scale), spectrum_curve(wavelengths, b, scale))
    if kind == "l2":
        return float(np.linalg.norm(a - b))
    if kind == "linf":
        return float(np.abs(a - b).max())
    raise ValueError(f"unknown objective {kind!r}: frechet, l2 or linf")


OBJECTIVES = ("frechet", "l2", "linf")


def distances(kind: str, spectra: np.ndarray, target: np.ndarray, axis: int = -1) -> np.ndarray:
    """Distances of many spectra (channels along `axis`) to one target on the same wavelengths in nm.

    With channels >= 30 nm apart and normalised values, the only coupling that can win in the Frechet
    recurrence is the diagonal, so its distance is the largest per-channel difference (tested against
    `frechet`), as L-infinity's is."""
    diff = np.moveaxis(np.asarray(spectra, dtype=float), axis, -1) - np.asarray(target, dtype=float)
    if kind in ("frechet", "linf"):
        return np.abs(diff).max(axis=-1)
    if kind == "l2":
        return np.sqrt((diff**2).sum(axis=-1))
    raise ValueError(f"unknown objective {kind!r}: {', '.join(OBJECTIVES)}")


def frechet_many_same_grid(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The Frechet distances of many spectra (rows) to one target on the same wavelengths in nm."""
    return distances("frechet", pred, target)
