"""Seeded noise processes shared by the simulators (registration errors, the synthetic car's suspension)."""

from __future__ import annotations

import numpy as np


def ar1_series(n: int, sigma: float, correlation: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) a stationary first-order autoregression with marginal standard deviation ``sigma`` (white when 0)."""
    out = np.empty(n)
    innovations = rng.normal(0.0, sigma, n)
    if n:
        out[0] = innovations[0]
    scale = np.sqrt(1.0 - correlation**2)
    for i in range(1, n):
        out[i] = correlation * out[i - 1] + scale * innovations[i]
    return out
