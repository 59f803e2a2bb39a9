"""Batch multi-start: random initial control sequences for the batched solver.

The batched solver itself, :func:`solve_batch` with :class:`BatchResult` and
:class:`BatchStrategy`, is :mod:`vsa_jax.ilqr.batch`; its names are re-exported here.
"""

from __future__ import annotations

import numpy as np

from .arraytypes import ArrayLike
from .ilqr.batch import SMALL_BATCH, BatchResult, BatchStrategy, best_index, resolve_strategy, solve_batch, take
from .problem import HybridProblem

__all__ = ["SMALL_BATCH", "BatchResult", "BatchStrategy", "best_index", "random_initial_controls", "resolve_strategy",
           "smooth_noise", "solve_batch", "take"]


def random_initial_controls(seed: int, batch: int, problem: HybridProblem, *, centre: ArrayLike | None = None,
                            amplitude: ArrayLike | None = None, num_knots: int = 8,
                            include_centre: bool = True) -> np.ndarray:
    """Smooth random control sequences inside the bounds, shape (B, N, m).

    Each sequence interpolates ``num_knots`` random knots linearly over the horizon. Knots
    are uniform in [centre - amplitude, centre + amplitude] intersected with the bounds;
    by default centre is the middle of the bounds (0 where unbounded) and amplitude half
    their width (1 where unbounded). With ``include_centre`` member 0 is the constant
    centre sequence, so the batch always contains the plain initial guess.
    """
    if batch < 1 or num_knots < 2:
        raise ValueError("need batch >= 1 and num_knots >= 2")
    lo, hi = problem.lower, problem.upper
    N, m = lo.shape
    finite = np.isfinite(lo) & np.isfinite(hi)
    lo_f, hi_f = np.where(finite, lo, 0.0), np.where(finite, hi, 0.0)
    mid = 0.5 * (lo_f + hi_f)
    half = np.where(finite, 0.5 * (hi_f - lo_f), 1.0)
    centre = mid if centre is None else np.broadcast_to(np.asarray(centre, float), (N, m))
    amplitude = half if amplitude is None else np.broadcast_to(np.asarray(amplitude, float), (N, m))
    rng = np.random.default_rng(seed)
    knots_t = np.linspace(0.0, 1.0, num_knots)
    t = np.linspace(0.0, 1.0, N)
    knots = rng.uniform(-1.0, 1.0, size=(batch, num_knots, m))
    shape = np.stack([np.stack([np.interp(t, knots_t, knots[b, :, j]) for j in range(m)], axis=1)
                      for b in range(batch)])
    u = np.clip(centre + amplitude * shape, lo, hi)
    if include_centre:
        u[0] = np.clip(centre, lo, hi)
    return u


def smooth_noise(rng: np.random.Generator, num_steps: int, knots: int, scale: ArrayLike) -> np.ndarray:
    """Random command perturbation (num_steps, m): Gaussian knots, linearly interpolated.

    ``rng`` continues the caller's stream (a generator it made from its ``seed``), so that
    several draws in a row differ."""
    scale = np.atleast_1d(np.asarray(scale, float))
    grid = np.linspace(0.0, 1.0, knots)
    t = np.linspace(0.0, 1.0, num_steps)
    vals = rng.normal(size=(knots, scale.size)) * scale
    return np.stack([np.interp(t, grid, vals[:, i]) for i in range(scale.size)], axis=1)
