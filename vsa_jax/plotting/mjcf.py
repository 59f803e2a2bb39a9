"""Figure of ``vsa-bench mjcf``: the two-link reach with MJX dynamics and by hand.

``trajectories`` maps a backend ("mjx", "hand") to ``t`` (N+1,) in s, ``x`` (N+1, 12)
and ``u`` (N, 4), the layout of :func:`vsa_jax.models.mjcf.from_mjcf` (joint angles,
joint velocities, motor angles, motor velocities; servo commands per joint).
"""

from __future__ import annotations

import matplotlib.pyplot as plt

from . import save_figure

_STYLE = {"mjx": {"ls": "-", "lw": 2.0, "alpha": 0.6}, "hand": {"ls": "--", "lw": 1.0}}


def reach_figure(trajectories: dict, target, path):
    """Joint angles with the target, and the servo commands, of every backend."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for backend, tr in trajectories.items():
        style = _STYLE.get(backend, {})
        for j, joint in enumerate(("shoulder", "elbow")):
            axes[0].plot(tr["t"], tr["x"][:, j], color=f"C{j}", label=f"{joint} ({backend})", **style)
            for i in (0, 1):
                axes[1].plot(tr["t"][:-1], tr["u"][:, 2 * j + i], color=f"C{2 * j + i}",
                             label=f"{joint} u{i + 1} ({backend})", **style)
    for q in target:
        axes[0].axhline(q, color="k", lw=0.5, ls=":")
    for ax, label in zip(axes, ("joint angle (rad)", "servo command (rad)")):
        ax.set_xlabel("t (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure(fig, path)
