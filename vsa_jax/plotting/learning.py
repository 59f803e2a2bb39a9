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
from matplotlib.ticker import MaxNLocator

from . import save_figure


def _phase_portrait(ax, result) -> None:
    executed = result.executed
    for x, _ in executed[1:-1]:
        ax.plot(x[:, 0], x[:, 1], color="0.7", lw=0.8)
    ax.plot(executed[0][0][:, 0], executed[0][0][:, 1], color="tab:red", lw=1.5, label="before learning")
    if len(executed) > 1:
        ax.plot(executed[-1][0][:, 0], executed[-1][0][:, 1], color="tab:blue", lw=1.5, label="after learning")
    ox = np.asarray(result.oracle.x)
    ax.plot(ox[:, 0], ox[:, 1], "k--", lw=1.0, label="true-plant optimum")
    ax.set(xlabel="q1 (rad)", ylabel="q2 (rad)", title="phase portrait on the true plant")
    ax.legend(fontsize=8)


def _prediction_error(ax, result) -> None:
    episodes = [0] + [e["episode"] for e in result.episodes]
    nm = np.array([result.pretrain["nmse"]] + [e["nmse"] for e in result.episodes])
    fields = [result.pretrain["fields"]] + [e["fields"] for e in result.episodes]
    lines = [ax.semilogy(episodes, nm[:, i], "o-", label=f"q{i + 1}'' residual")[0] for i in range(nm.shape[1])]
    ax.set(xlabel="episode (0 = after pre-training)", ylabel="nMSE on the true optimal trajectory",
           title="prediction error of the learned residual")
    twin = ax.twinx()
    lines += twin.plot(episodes, fields, "s:", color="0.4", label="receptive fields")
    twin.set_ylabel("receptive fields")
    ax.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="upper right")


def _task_error(ax, result, eps_T: float) -> None:
    miss = [result.before["error_max"]] + [e["error_max"] for e in result.episodes]
    ax.semilogy(range(len(miss)), miss, "o-", label="largest gripper miss")
    ax.axhline(eps_T, color="tab:red", ls="--", lw=1, label=f"eps_T = {eps_T} m")
    ax.set(xlabel="episode (0 = analytic plan)", ylabel="gripper miss on the true plant (m)",
           title="task error on the true plant")
    ax.legend(fontsize=8)


def plot_learning(path: Path, result, title: str, eps_T: float = 0.04) -> Path:
    """result: a ``vsa_jax.learning.ilqg_ld.LearningResult`` of the brachiator."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    _phase_portrait(axes[0], result)
    _prediction_error(axes[1], result)
    _task_error(axes[2], result, eps_T)
    for ax in axes[1:]:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # episodes
    fig.suptitle(title)
    return save_figure(fig, path)
