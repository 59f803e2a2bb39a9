"""Figures of the brachiation experiments (R3-R8) in the thesis' style (figs. 4.6-4.13).

- ``plot_swing``: stick-figure sequence of the robot between its bars (world frame:
  each phase's pivot placed at its bar), then joint and motor angles, and elbow torque,
  spring tension and stiffness over time;
- ``plot_sweep``: cost, peak tension and peak stiffness versus the swing time (R6);
- ``plot_reach``: final miss distance versus bar distance, variable vs constant
  stiffness (R5).

Inputs are NumPy arrays; the physical quantities come from ``models.brachiation``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from ..models import brachiation as br
from . import save_figure


def phase_times(steps: Sequence[int], durations) -> np.ndarray:
    """Start time of every step and the final time, (N+1,), s."""
    t = [0.0]
    for n, T in zip(steps, np.asarray(durations, float)):
        t.extend(t[-1] + (np.arange(1, n + 1) * T / n))
    return np.asarray(t)


def actuator_profiles(x, robot: br.BrachiationParams) -> dict:
    """Elbow torque (N m), spring tension (N) and stiffness (N m/rad) along states x (N+1, 8).

    The MACCEPA is the same in every phase (``swap_links`` swaps only the links), so one
    parameter set serves a whole multi-phase trajectory.
    """
    xs = jnp.asarray(x)
    f = lambda fn: np.asarray(jax.vmap(fn, in_axes=(0, None))(xs, robot))  # noqa: E731
    return {"torque": f(br.joint_torque), "tension": f(br.spring_tension),
            "stiffness": f(br.joint_stiffness)}


def _world_pivots(bars: Sequence[float]) -> np.ndarray:
    """x-coordinate of the handhold of each phase: every swing moves on by its bar distance."""
    return np.concatenate([[0.0], np.cumsum(bars)[:-1]])


def draw_sticks(ax, x, steps: Sequence[int], robots: Sequence[br.BrachiationParams],
                bars: Sequence[float], d_rear: float | None = None, frames: int = 12):
    """Stick-figure sequence: ``frames`` postures per phase, darker later in the phase."""
    pivots = _world_pivots(bars)
    bar_x = list(pivots) + [pivots[-1] + bars[-1]]
    if d_rear is not None:
        bar_x = [-d_rear] + bar_x
    ax.plot(bar_x, np.zeros(len(bar_x)), "ko", ms=7, zorder=5)
    k0 = 0
    cmap = plt.get_cmap("viridis")
    for j, n in enumerate(steps):
        idx = np.linspace(k0, k0 + n, frames).round().astype(int)
        for i, k in enumerate(idx):
            xk = jnp.asarray(x[k])
            e = np.asarray(br.elbow_position(xk, robots[j])) + [pivots[j], 0.0]
            g = np.asarray(br.gripper_position(xk, robots[j])) + [pivots[j], 0.0]
            c = cmap(0.15 + 0.75 * i / max(frames - 1, 1))
            ax.plot([pivots[j], e[0], g[0]], [0.0, e[1], g[1]], "-", color=c, lw=1.5, alpha=0.8)
            ax.plot([e[0]], [e[1]], "o", color=c, ms=3)
        k0 += n
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)


def plot_swing(path: Path, x, u, steps: Sequence[int], durations, robots, bars, title: str = "",
               d_rear: float | None = None, hold_u2: float | None = None) -> Path:
    """Stick figures plus angles, torque, tension and stiffness over time (fig. 4.6 style).

    x (N+1, 8) states, u (N, 2) commands; ``hold_u2`` the constant pre-tension (R4),
    drawn instead of u[:, 1].
    """
    x, u = np.asarray(x), np.asarray(u)
    t = phase_times(steps, durations)
    prof = actuator_profiles(x, robots[0])
    u_eff = u.copy()
    if hold_u2 is not None:
        u_eff[:, 1] = hold_u2
    fig = plt.figure(figsize=(11, 8))
    gs = fig.add_gridspec(3, 2, height_ratios=[1.3, 1, 1])
    draw_sticks(fig.add_subplot(gs[0, :]), x, steps, robots, bars, d_rear)
    ax = fig.add_subplot(gs[1, 0])
    ax.plot(t, x[:, 0], label="q1")
    ax.plot(t, x[:, 1], label="q2")
    ax.set_ylabel("joint angle (rad)")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(gs[1, 1])
    for i, name in enumerate(("qm1", "qm2")):
        line, = ax.plot(t, x[:, 4 + i], label=name)
        ax.step(t[:-1], u_eff[:, i], where="post", ls=":", color=line.get_color(), label=f"u{i + 1}")
    ax.set_ylabel("motor angle (rad)")
    ax.legend(fontsize=8, ncol=2)
    ax = fig.add_subplot(gs[2, 0])
    ax.plot(t, prof["torque"], color="C3")
    ax.set_ylabel("elbow torque (N m)")
    ax2 = ax.twinx()
    ax2.plot(t, prof["tension"], color="C4", ls="--")
    ax2.set_ylabel("spring tension (N)", color="C4")
    ax = fig.add_subplot(gs[2, 1])
    ax.plot(t, prof["stiffness"], color="C2")
    ax.set_ylabel("stiffness (N m/rad)")
    for a in fig.axes[1:]:
        a.set_xlabel("time (s)")
        for tj in np.cumsum(durations)[:-1]:
            a.axvline(tj, color="k", lw=0.6, ls="--")
        a.grid(alpha=0.3)
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_sweep(path: Path, sweep: Sequence[dict], T_opt: float, J_opt: float) -> Path:
    """Cost, peak tension and peak stiffness vs fixed swing time, the optimum marked (R6)."""
    T = [r["T"] for r in sweep]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for ax, key, label in zip(axes, ("cost", "peak_tension_N", "peak_stiffness_Nm_per_rad"),
                              ("cost J", "peak spring tension (N)", "peak stiffness (N m/rad)")):
        ax.plot(T, [r[key] for r in sweep], "o-")
        ax.set_xlabel("swing time T (s)")
        ax.set_ylabel(label)
        ax.axvline(T_opt, color="C3", ls="--", label=f"optimal T = {T_opt:.3f} s")
        ax.grid(alpha=0.3)
    axes[0].plot([T_opt], [J_opt], "r*", ms=12)
    axes[0].legend(fontsize=8)
    return save_figure(fig, path)


def plot_reach(path: Path, tables: dict, tolerance: float = 0.01) -> Path:
    """Miss distance vs target bar distance for each stiffness mode (R5)."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name, rows in tables.items():
        rows = sorted(rows, key=lambda r: r["d_R"])
        ax.semilogy([r["d_R"] for r in rows], [max(r["miss_m"], 1e-5) for r in rows], "o-", label=name)
    ax.axhline(tolerance, color="k", ls="--", lw=0.8, label=f"{tolerance * 100:.0f} cm")
    ax.set_xlabel("target bar distance d_R (m)")
    ax.set_ylabel("final gripper miss (m)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    return save_figure(fig, path)
