"""Figures of the brachiation experiments (R3-R8) in the thesis' style (figs. 4.6-4.13).

- ``plot_swing``: stick-figure sequence of the robot between its bars (world frame:
  each phase's pivot placed at its bar), then joint and motor angles, and elbow torque,
  spring tension and stiffness over time;
- ``plot_sweep``: cost, peak tension and peak stiffness versus the swing time (R6);
- ``plot_reach``: final miss distance versus bar distance, variable vs constant
  stiffness (R5).

Inputs are NumPy arrays; the physical quantities come from ``models.brachiation``, each
evaluated along a whole trajectory by one compiled function.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from ..models import brachiation as br
from ..problem import time_grid
from . import save_figure


@jax.jit
def _profiles(xs, robot):
    along = lambda fn: jax.vmap(fn, in_axes=(0, None))(xs, robot)  # noqa: E731
    return along(br.joint_torque), along(br.spring_tension), along(br.joint_stiffness)


def actuator_profiles(x, robot: br.BrachiationParams) -> dict:
    """Elbow torque (N m), spring tension (N) and stiffness (N m/rad) along states x (N+1, 8).

    The MACCEPA is the same in every phase (``swap_links`` swaps only the links), so one
    parameter set serves a whole multi-phase trajectory.
    """
    torque, tension, stiffness = (np.asarray(a) for a in _profiles(jnp.asarray(x), robot))
    return {"torque": torque, "tension": tension, "stiffness": stiffness}


@jax.jit
def _elbows_and_grippers(xs, robot):
    return (jax.vmap(br.elbow_position, in_axes=(0, None))(xs, robot),
            jax.vmap(br.gripper_position, in_axes=(0, None))(xs, robot))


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
        elbows, grippers = (np.asarray(a) + [pivots[j], 0.0]
                            for a in _elbows_and_grippers(jnp.asarray(np.asarray(x)[idx]), robots[j]))
        for i, (e, g) in enumerate(zip(elbows, grippers)):
            c = cmap(0.15 + 0.75 * i / max(frames - 1, 1))
            ax.plot([pivots[j], e[0], g[0]], [0.0, e[1], g[1]], "-", color=c, lw=1.5, alpha=0.8)
            ax.plot([e[0]], [e[1]], "o", color=c, ms=3)
        k0 += n
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)


def plot_swing(path: Path, x, u, steps: Sequence[int], durations, robots, bars, title: str = "",
               d_rear: float | None = None) -> Path:
    """Stick figures plus angles, torque, tension and stiffness over time (fig. 4.6 style).

    x (N+1, 8) states, u (N, 2) the commands applied (a held pre-tension in its column, as
    the experiments save them).
    """
    x, u = np.asarray(x), np.asarray(u, dtype=np.float64)
    t = time_grid(steps, durations)
    prof = actuator_profiles(x, robots[0])
    fig = plt.figure(figsize=(11, 8.5))
    gs = fig.add_gridspec(3, 2, height_ratios=[1.3, 1, 1])
    ax = fig.add_subplot(gs[0, :])
    draw_sticks(ax, x, steps, robots, bars, d_rear)
    ax.set_title("postures (darker: later in each phase), bars as dots")
    _plot_angles(fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[1, 1]), t, x, u)
    _plot_elbow(fig.add_subplot(gs[2, 0]), fig.add_subplot(gs[2, 1]), t, prof)
    for a in fig.axes[1:]:
        a.set_xlabel("time (s)")
        for tj in np.cumsum(durations)[:-1]:
            a.axvline(tj, color="k", lw=0.6, ls="--")
        a.grid(alpha=0.3)
    fig.suptitle(title)
    return save_figure(fig, path)


def _plot_angles(ax_joints, ax_motors, t, x, u) -> None:
    """Joint angles; motor angles with the servo commands they track (dotted)."""
    ax_joints.plot(t, x[:, 0], label="q1 (shoulder)")
    ax_joints.plot(t, x[:, 1], label="q2 (elbow)")
    ax_joints.set(ylabel="joint angle (rad)", title="joint angles")
    ax_joints.legend(fontsize=8)
    for i, name in enumerate(("qm1 (equilibrium)", "qm2 (pre-tension)")):
        line, = ax_motors.plot(t, x[:, 4 + i], label=name)
        ax_motors.step(t[:-1], u[:, i], where="post", ls=":", color=line.get_color(), label=f"u{i + 1} command")
    ax_motors.set(ylabel="motor angle (rad)", title="servo motors and commands")
    ax_motors.legend(fontsize=8, ncol=2)


def _plot_elbow(ax_torque, ax_stiffness, t, prof) -> None:
    """Elbow torque with the spring tension (twin axis), and the joint stiffness."""
    torque, = ax_torque.plot(t, prof["torque"], color="C3", label="elbow torque")
    ax_torque.set(ylabel="elbow torque (N m)", title="MACCEPA torque and spring tension")
    ax_tension = ax_torque.twinx()
    tension, = ax_tension.plot(t, prof["tension"], color="C4", ls="--", label="spring tension")
    ax_tension.set_ylabel("spring tension (N)", color="C4")
    ax_torque.legend(handles=[torque, tension], fontsize=8)
    ax_stiffness.plot(t, prof["stiffness"], color="C2")
    ax_stiffness.set(ylabel="stiffness (N m/rad)", title="elbow stiffness")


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
    axes[0].plot([T_opt], [J_opt], "r*", ms=12, label=f"optimum J = {J_opt:.3f}")
    axes[0].legend(fontsize=8)
    fig.suptitle("R6: swings of fixed duration T around the optimal one")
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
