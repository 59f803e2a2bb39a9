"""Figures of the one-link reaching experiments R1, R2 (thesis Figs. 3.5-3.7 style).

Each record is a dict from ``vsa_jax.experiments.reaching`` with the trajectories
``t`` (N+1,) in s, ``x`` (N+1, n), ``u`` (N, 3) applied commands, ``b`` (N,) damping
(N m s/rad), ``xi`` (N,) damping ratio and the settling time ``settling_s`` (s).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from . import save_figure

_LABELS = {"fixed_xi": r"fixed $\xi = 1$", "fixed_b": "optimal fixed b", "variable_b": "optimal variable b"}


def _panels(axes, records: dict, q_target: float):
    """Position (with q* and each settling time), velocity, damping and damping ratio."""
    for name, rec in records.items():
        t, x = rec["t"], rec["x"]
        ts = t[:-1]
        label = _LABELS.get(name, name)
        axes[0].plot(t, x[:, 0], label=label)
        axes[1].plot(t, x[:, 1], label=label)
        axes[2].plot(ts, rec["b"], label=label)
        axes[3].plot(ts, np.where(np.isfinite(rec["xi"]), rec["xi"], np.nan), label=label)
        if np.isfinite(rec["settling_s"]):
            axes[0].axvline(rec["settling_s"], color=axes[0].lines[-1].get_color(), ls=":", lw=0.8)
    axes[0].axhline(q_target, color="k", lw=0.5, ls="--")
    for ax, lab in zip(axes, ("q (rad)", "q' (rad/s)", "b (N m s/rad)", r"damping ratio $\xi$")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    handles, _ = axes[0].get_legend_handles_labels()
    handles += [Line2D([], [], color="k", lw=0.5, ls="--", label="target q*"),
                Line2D([], [], color="gray", lw=0.8, ls=":", label="settling time")]
    axes[0].legend(handles=handles, fontsize=8)


def plot_r1(records: dict, path, q_target: float) -> Path:
    """Position, velocity, damping and damping ratio of the three R1 schemes."""
    fig, axes = plt.subplots(4, 1, figsize=(6, 8), sharex=True)
    _panels(axes, records, q_target)
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title("R1: reaching with fixed motor commands")
    return save_figure(fig, path, dpi=120)


def plot_r2(servo: dict, path, q_target: float, servo_a: float = 20.0) -> Path:
    """R2: one column per servo speed ("fast": ideal servos, "slow": second-order servos of
    bandwidth ``servo_a`` in rad/s); position, velocity, damping, damping ratio and the
    motor commands u1, u2 of optimal fixed vs variable damping (first second shown)."""
    titles = {"fast": "fast (ideal) servos", "slow": f"slow servos (a = {servo_a:g} rad/s)"}
    labels = list(servo)
    fig, axes = plt.subplots(6, len(labels), figsize=(5 * len(labels), 11), sharex=True, squeeze=False)
    for c, label in enumerate(labels):
        records = {k: v for k, v in servo[label].items() if k in ("fixed_b", "variable_b")}
        _panels(axes[:4, c], records, q_target)
        for name, rec in records.items():
            axes[4, c].plot(rec["t"][:-1], rec["u"][:, 0], label=_LABELS[name])
            axes[5, c].plot(rec["t"][:-1], rec["u"][:, 1], label=_LABELS[name])
        axes[4, c].set_ylabel("u1 (rad)")
        axes[5, c].set_ylabel("u2 (rad)")
        for ax in axes[4:, c]:
            ax.grid(alpha=0.3)
        axes[5, c].set_xlabel("t (s)")
        axes[0, c].set_title(f"R2: {titles.get(label, label + ' servos')}")
        axes[0, c].set_xlim(0.0, min(1.0, float(records["fixed_b"]["t"][-1])))
    fig.suptitle("R2: motor commands optimised, optimal fixed vs variable damping")
    return save_figure(fig, path, dpi=120)
