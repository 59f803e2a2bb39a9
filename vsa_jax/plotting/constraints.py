"""Figures of the constraints experiment (``vsa-bench constraints``).

- ``plot_grasp``: the gripper's path into the target bar with the grasp as a penalty
  weight and as an equality (the whole swing and a close-up of the bar), and the final
  miss of every solve of the experiment on a log scale;
- ``plot_motor_limits``: the equilibrium and pre-tension motor angles over the swing,
  without and with their limits, the region beyond each limit shaded and the steps where
  a limit is active (positive multiplier) marked.

Inputs are NumPy arrays; the gripper positions come from ``models.brachiation``,
evaluated along a whole trajectory by one compiled function.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch

from ..models import brachiation as br
from . import save_figure


@jax.jit
def _grippers(xs, robot):
    return jax.vmap(br.gripper_position, in_axes=(0, None))(xs, robot)


def plot_grasp(path: Path, trajectories: Mapping[str, np.ndarray], robot: br.BrachiationParams, d_R: float,
               rows: Sequence[Mapping], miss_tol: float, title: str = "") -> Path:
    """Gripper paths (m) of the single swing for each label -> states (N+1, 8), the whole
    swing and a close-up around the bar at (d_R, 0); then the final miss (m) of every
    row (dicts with "name", "constraint", "shooting", "miss_m", "status"), log scale, with
    ``miss_tol`` and the 1 cm reach tolerance marked."""
    fig = plt.figure(figsize=(13, 4.6))
    gs = fig.add_gridspec(1, 3, width_ratios=[1.1, 1.0, 1.5])
    ax_path, ax_zoom, ax_miss = (fig.add_subplot(gs[0, i]) for i in range(3))
    styles = ("-", "--", ":", "-.")
    for i, (label, x) in enumerate(trajectories.items()):
        r = np.asarray(_grippers(jnp.asarray(x), robot))
        for ax in (ax_path, ax_zoom):
            ax.plot(r[:, 0], r[:, 1], styles[i % len(styles)], color=f"C{i}", lw=1.6, label=label)
            ax.plot(r[-1, 0], r[-1, 1], "o", color=f"C{i}", ms=5)
        miss_mm = 1e3 * float(np.hypot(r[-1, 0] - d_R, r[-1, 1]))
        ax_zoom.annotate(f"miss {miss_mm:.2g} mm", (r[-1, 0], r[-1, 1]), textcoords="offset points",
                         xytext=(6, -12 - 12 * i), color=f"C{i}", fontsize=8)
    for ax in (ax_path, ax_zoom):
        ax.plot([d_R], [0.0], "k+", ms=14, mew=2, label=f"bar at d_R = {d_R} m", zorder=5)
        ax.set_xlabel("gripper x (m)")
        ax.set_ylabel("gripper y (m)")
        ax.grid(alpha=0.3)
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_zoom.set_aspect("equal", adjustable="box")
    ax_path.plot([0.0], [0.0], "ko", ms=6, label="handhold")
    ax_path.set_title("gripper path over the swing")
    ax_path.legend(fontsize=7, loc="lower left")
    w = 0.012
    ax_zoom.set_xlim(d_R - w, d_R + w)
    ax_zoom.set_ylim(-w, w)
    ax_zoom.set_title("close-up at the bar (+-12 mm)")
    labels = [f"{r['name']}\n{r['constraint']}, {r['shooting']}" for r in rows]
    misses = [max(float(r["miss_m"]), 1e-13) for r in rows]
    colors = ["C0" if r["constraint"] == "penalty" else "C1" for r in rows]
    bars = ax_miss.barh(np.arange(len(rows)), misses, color=colors)
    for bar, r in zip(bars, rows):
        if r["status"] != "converged":
            bar.set_hatch("//")
            bar.set_edgecolor("k")
    ax_miss.set_xscale("log")
    ax_miss.set_yticks(np.arange(len(rows)), labels, fontsize=7)
    ax_miss.invert_yaxis()
    ax_miss.axvline(miss_tol, color="C3", ls="--", lw=1, label=f"{miss_tol:g} m (required of the equality)")
    ax_miss.axvline(0.01, color="k", ls=":", lw=1, label="1 cm (the reach tolerance)")
    handles = ax_miss.get_legend_handles_labels()[0] + [
        Patch(color="C0", label="penalty weight"), Patch(color="C1", label="grasp as an equality"),
        Patch(facecolor="w", edgecolor="k", hatch="//", label="not converged")]
    ax_miss.set_xlabel("largest gripper miss at a phase end (m, log scale)")
    ax_miss.set_title("miss of every solve")
    ax_miss.legend(handles=handles, fontsize=7, loc="lower right")
    ax_miss.grid(alpha=0.3, axis="x", which="both")
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_motor_limits(path: Path, trajectories: Mapping[str, np.ndarray], t: np.ndarray,
                      limits: Mapping[str, tuple[float, float]], active: Mapping[str, np.ndarray],
                      title: str = "") -> Path:
    """Motor angles qm1, qm2 (rad) against time t (N+1,) s for each label -> states
    (N+1, 8); ``limits``: label -> (qm1_max, qm2_max) rad, drawn as lines with the region
    above shaded; ``active``: label -> (N, 2) bool, the steps whose multiplier is positive,
    marked on the curve."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2), sharex=True)
    names = ("qm1, equilibrium motor", "qm2, pre-tension motor")
    for i, (label, x) in enumerate(trajectories.items()):
        x = np.asarray(x)
        for m, ax in enumerate(axes):
            ax.plot(t, x[:, 4 + m], color=f"C{i}", lw=1.5, label=label)
            if label in limits:
                lim = limits[label][m]
                ax.axhline(lim, color=f"C{i}", ls="--", lw=1, label=f"limit {lim:g} rad")
                ax.axhspan(lim, np.pi / 2 + 0.15, color=f"C{i}", alpha=0.08)
                on = np.asarray(active[label])[:, m]
                ax.plot(t[:-1][on], x[:-1, 4 + m][on], "o", color=f"C{i}", ms=3.5, mfc="none",
                        label=f"active ({int(on.sum())} steps)")
    for m, ax in enumerate(axes):
        ax.axhline(np.pi / 2, color="k", lw=0.8, ls=":", label="command bound pi/2")
        ax.set_ylim(top=np.pi / 2 + 0.15)
        ax.set(xlabel="time (s)", ylabel="motor angle (rad)", title=f"{names[m]} (limit dashed, beyond shaded)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3)
    fig.suptitle(title)
    return save_figure(fig, path)
