"""Figures of the MACCEPA co-design experiment (``vsa-bench codesign``).

- :func:`plot_history`: optimal cost J* against the design iteration, the design
  variables relative to the thesis' design and the swing time along the path;
- :func:`plot_profiles`: elbow stiffness and spring tension over the swing, initial
  against final design (the re-solved optimal swings);
- :func:`plot_range`: optimal cost and final miss distance against the bar distance d_R
  for both designs.

Inputs are plain Python/NumPy values (the experiment's JSON rows and solution arrays);
the physical quantities come from ``models.brachiation``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from ..problem import time_grid
from . import save_figure


def plot_history(path: Path, history: Sequence[dict], design_names: Sequence[str],
                 initial_design: Sequence[float], title: str = "") -> Path:
    """J* against iteration, design / thesis design and T against iteration.

    history: rows with "iteration", "design" (list aligned with design_names), "cost" and
    "T" (s).
    """
    it = [h["iteration"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    ax = axes[0]
    ax.plot(it, [h["cost"] for h in history], "o-", color="C0", label="J*(design, T)")
    ax.set_xlabel("design iteration")
    ax.set_ylabel("optimal cost J* (-)")
    ax.set_title("optimal swing cost")
    ax.legend(fontsize=8)
    ax = axes[1]
    d = np.asarray([h["design"] for h in history], float) / np.asarray(initial_design, float)
    for i, name in enumerate(design_names):
        ax.plot(it, d[:, i], "o-", ms=3, label=name)
    ax.axhline(1.0, color="k", lw=0.6)
    ax.set_xlabel("design iteration")
    ax.set_ylabel("design / thesis design (-)")
    ax.set_yscale("log")
    ax.set_title("MACCEPA design path")
    ax.legend(fontsize=8)
    ax = axes[2]
    ax.plot(it, [h["T"] for h in history], "o-", color="C3", label="swing time T")
    ax.set_xlabel("design iteration")
    ax.set_ylabel("T (s)")
    ax.set_title("swing time")
    ax.legend(fontsize=8)
    for a in axes:
        a.grid(alpha=0.3, which="both")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def plot_profiles(path: Path, runs: dict, title: str = "") -> Path:
    """Elbow stiffness and spring tension over time for each labelled run.

    runs: label -> {"T": swing time (s), "stiffness": (N+1,) N m/rad, "tension": (N+1,) N}
    along the run's states (``models.brachiation.joint_stiffness`` / ``spring_tension``
    of that run's design).
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for (label, r), color in zip(runs.items(), ("C0", "C3", "C2", "C1")):
        k, f = np.asarray(r["stiffness"]), np.asarray(r["tension"])
        t = time_grid([k.shape[0] - 1], [r["T"]])
        axes[0].plot(t, k, color=color, label=label)
        axes[1].plot(t, f, color=color, label=label)
    axes[0].set_ylabel("elbow stiffness (N m/rad)")
    axes[0].set_title("MACCEPA joint stiffness")
    axes[1].set_ylabel("spring tension (N)")
    axes[1].set_title("MACCEPA spring tension")
    for a in axes:
        a.set_xlabel("time (s)")
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="upper left")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def plot_range(path: Path, rows: Sequence[dict], tolerance: float = 0.01, title: str = "") -> Path:
    """J* and final miss distance against d_R, initial vs final design.

    rows: {"d_R", "cost_initial", "cost_final", "miss_initial_m", "miss_final_m"}.
    """
    rows = sorted(rows, key=lambda r: r["d_R"])
    d = [r["d_R"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for key, label, color in (("initial", "thesis design", "C0"), ("final", "co-designed", "C3")):
        axes[0].plot(d, [r[f"cost_{key}"] for r in rows], "o-", color=color, label=label)
        axes[1].semilogy(d, [max(r[f"miss_{key}_m"], 1e-6) for r in rows], "o-", color=color,
                         label=label)
    axes[1].axhline(tolerance, color="k", ls="--", lw=0.8, label=f"reach tolerance {tolerance * 100:.0f} cm")
    axes[0].set_ylabel("optimal cost J* (-)")
    axes[0].set_title("cost at the per-target optimal T")
    axes[1].set_ylabel("final gripper miss (m)")
    axes[1].set_title("miss distance")
    for a in axes:
        a.set_xlabel("target bar distance d_R (m)")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)

