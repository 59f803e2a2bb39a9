"""Figures of the learning experiments (R12-R15, thesis figs. 6.x).

``plot_learning``: left, the q1-q2 phase portrait on the true plant — the analytic plan
executed before learning (red), the intermediate iLQG-LD episodes (grey), the final one
(blue) and the true plant's optimum (black, dashed); middle, nMSE of the learned residual
per output per episode (0 = after pre-training) with the receptive-field count; right, the
gripper miss per episode against eps_T.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from . import save_figure


def plot_learning(path: Path, result, title: str, eps_T: float = 0.04) -> Path:
    """result: a ``vsa_jax.learning.ilqg_ld.LearningResult``."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    executed = result.executed
    for x, _ in executed[1:-1]:
        ax.plot(x[:, 0], x[:, 1], color="0.7", lw=0.8)
    ax.plot(executed[0][0][:, 0], executed[0][0][:, 1], color="tab:red", lw=1.5, label="before learning")
    if len(executed) > 1:
        ax.plot(executed[-1][0][:, 0], executed[-1][0][:, 1], color="tab:blue", lw=1.5, label="after learning")
    ox = np.asarray(result.oracle.x)
    ax.plot(ox[:, 0], ox[:, 1], "k--", lw=1.0, label="true-plant optimum")
    ax.set_xlabel("q1 (rad)")
    ax.set_ylabel("q2 (rad)")
    ax.legend(fontsize=8)
    ax.set_title("phase portrait on the true plant")

    eps = [0] + [e["episode"] for e in result.episodes]
    nm = np.array([result.pretrain["nmse"]] + [e["nmse"] for e in result.episodes])
    fields = [result.pretrain["fields"]] + [e["fields"] for e in result.episodes]
    ax = axes[1]
    for i in range(nm.shape[1]):
        ax.semilogy(eps, nm[:, i], "o-", label=f"q{i + 1}'' residual")
    ax.set_xlabel("episode (0 = after pre-training)")
    ax.set_ylabel("nMSE on the true optimal trajectory")
    ax.legend(fontsize=8, loc="upper left")
    twin = ax.twinx()
    twin.plot(eps, fields, "s:", color="0.4")
    twin.set_ylabel("receptive fields")

    ax = axes[2]
    miss = [result.before["error_max"]] + [e["error_max"] for e in result.episodes]
    ax.semilogy(range(len(miss)), miss, "o-")
    ax.axhline(eps_T, color="tab:red", ls="--", lw=1, label=f"eps_T = {eps_T} m")
    ax.set_xlabel("episode (0 = analytic plan)")
    ax.set_ylabel("gripper miss on the true plant (m)")
    ax.legend(fontsize=8)
    fig.suptitle(title)
    return save_figure(fig, path)
