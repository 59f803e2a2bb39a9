"""Figures of the receding-horizon experiment (``vsa-bench mpc``).

- ``plot_hopper_runs``: each controller's run under a push on the event-based simulator:
  the hip's path, its height, the forward speed and the body angle over time, pushes
  shaded, falls marked;
- ``plot_swing_paths``: the gripper's path of each controller on the plant with the wrong
  mass, the bars, the target with the success tolerance, and a close-up of the arrival;
- ``plot_replan_times``: the wall time of every re-plan against the time between
  re-plans (below it: the controller keeps up with real time).
- ``plot_success_rates``: each controller's success rate over every hopper case's family
  of perturbed pushes.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from ..models import brachiation as br
from . import save_figure
from .hopper import mark_pushes

_COLORS = {"periodic_gains": "tab:blue", "ilqr_gains": "tab:orange", "open_loop": "tab:gray", "mpc": "tab:green",
           "mpc_without_cost_to_go": "tab:olive"}


def _color(name: str, i: int) -> str:
    return _COLORS.get(name, f"C{i}")


def plot_hopper_runs(path: Path, runs: dict, push, title: str = "") -> Path:
    """runs: controller -> {"t" (T,), "x" (T, 10), "fallen", "fall_time"}; push: rows
    (t_start, duration, force) in s, s, N."""
    fig, axes = plt.subplots(4, 1, figsize=(10, 12))
    ax_path, ax_y, ax_v, ax_phi = axes
    for i, (name, run) in enumerate(runs.items()):
        t, x = np.asarray(run["t"]), np.asarray(run["x"])
        end = len(t)
        if run["fallen"] and run["fall_time"] is not None:
            end = int(np.searchsorted(t, run["fall_time"])) + 1
        label = name + (f" (fell at {run['fall_time']:.2f} s)" if run["fallen"] else " (kept hopping)")
        c = _color(name, i)
        ax_path.plot(x[:end, 0], x[:end, 1], color=c, lw=1.2, label=label)
        ax_y.plot(t[:end], x[:end, 1], color=c, lw=1.2, label=label)
        ax_v.plot(t[:end], x[:end, 5], color=c, lw=1.2, label=label)
        ax_phi.plot(t[:end], np.rad2deg(x[:end, 3]), color=c, lw=1.2, label=label)
        if run["fallen"]:
            k = end - 1
            ax_path.plot(x[k, 0], x[k, 1], "x", color=c, ms=10, mew=2)
            for ax, v in ((ax_y, x[k, 1]), (ax_v, x[k, 5]), (ax_phi, np.rad2deg(x[k, 3]))):
                ax.plot(t[k], v, "x", color=c, ms=10, mew=2)
    ax_path.axhline(0.0, color="k", lw=0.8)
    ax_path.set(xlabel="hip position x (m)", ylabel="hip height y (m)", title="path of the hip (x: fall)")
    ax_y.set(ylabel="hip height y (m)")
    ax_v.set(ylabel="forward speed x' (m/s)")
    ax_phi.set(ylabel="body angle phi (deg)", xlabel="time (s)")
    mark_pushes((ax_y, ax_v, ax_phi), push)
    for ax in axes:
        ax.grid(alpha=0.3)
    ax_path.legend(fontsize=8)
    ax_y.set_title("pushes shaded (red: forward, purple: backward)")
    fig.suptitle(title)
    return save_figure(fig, path, dpi=100)


@jax.jit
def _gripper_paths(x, robot):
    return jax.vmap(br.gripper_position, in_axes=(0, None))(x, robot)


def _gripper_path(x, robot) -> np.ndarray:
    return np.asarray(_gripper_paths(jnp.asarray(x), robot))


def plot_swing_paths(path: Path, paths: dict, robot: br.BrachiationParams, d_left: float, d_right: float,
                     misses: dict, tolerance: float, title: str = "") -> Path:
    """paths: controller -> states (N + 1, 8) on the plant (the gripper drawn relative to
    the bar held, at the origin); misses: controller -> final miss (m); tolerance (m)."""
    fig, (ax, ax_zoom) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [1.6, 1]})
    target = np.array([d_right, 0.0])
    for a in (ax, ax_zoom):
        a.plot([-d_left, 0.0, d_right], [0.0, 0.0, 0.0], "ko", ms=7, zorder=5)
        a.add_patch(plt.Circle(tuple(target), tolerance, color="tab:green", alpha=0.12, lw=0))
        a.add_patch(plt.Circle(tuple(target), tolerance, color="tab:green", fill=False, ls="--", lw=0.8))
    for i, (name, x) in enumerate(paths.items()):
        g = _gripper_path(x, robot)
        c = _color(name, i)
        label = f"{name}: miss {100 * misses[name]:.1f} cm"
        for a in (ax, ax_zoom):
            a.plot(g[:, 0], g[:, 1], color=c, lw=1.4, label=label)
            a.plot(g[-1, 0], g[-1, 1], "o", color=c, ms=6)
    ax.set(xlabel="x (m), bar held at 0", ylabel="y (m)", title="gripper path (dots: bars, end points)")
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="lower left")
    span = max(2.5 * tolerance, 1.3 * max(misses.values()))
    ax_zoom.set(xlim=(d_right - span, d_right + span), ylim=(-span, span), xlabel="x (m)", ylabel="y (m)",
                title=f"arrival at the bar (circle: {100 * tolerance:.0f} cm tolerance)")
    ax_zoom.set_aspect("equal")
    for a in (ax, ax_zoom):
        a.grid(alpha=0.3)
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_replan_times(path: Path, cases: dict) -> Path:
    """cases: label -> (re-plan wall times (R,) in ms, time between re-plans in s)."""
    fig, axes = plt.subplots(1, len(cases), figsize=(6 * len(cases), 3.8), squeeze=False)
    for ax, (label, (ms, interval)) in zip(axes[0], cases.items()):
        ms = np.asarray(ms)
        t = np.arange(ms.size) * interval
        ax.plot(t, ms, ".", ms=3, color="tab:green", label=f"re-plan (mean {ms.mean():.1f} ms)")
        ax.axhline(1e3 * interval, color="tab:red", ls="--", lw=1,
                   label=f"time between re-plans ({1e3 * interval:.0f} ms)")
        ax.set(xlabel="time of the re-plan (s)", ylabel="wall time (ms)", title=f"{label}: compute per re-plan")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_success_rates(path: Path, rows: list, title: str = "") -> Path:
    """rows: the hopper's rows of ``mpc.json`` (``case``, ``controller``, ``success_rate``,
    ``perturbations``): one cell per case and controller, its share of the case's runs
    (the push and its perturbed copies) without a fall."""
    cases = list(dict.fromkeys(r["case"] for r in rows))
    names = list(dict.fromkeys(r["controller"] for r in rows))
    rate = np.full((len(cases), len(names)), np.nan)
    text = {}
    for r in rows:
        i, j = cases.index(r["case"]), names.index(r["controller"])
        n = 1 + len(r["perturbations"])
        rate[i, j] = r["success_rate"]
        text[i, j] = f"{round(r['success_rate'] * n)}/{n}"
    fig, ax = plt.subplots(figsize=(2.0 * len(names) + 4.0, 0.45 * len(cases) + 1.8))
    image = ax.imshow(rate, cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
    for (i, j), label in text.items():
        ax.text(j, i, label, ha="center", va="center", fontsize=9)
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right")
    ax.set_yticks(range(len(cases)), cases)
    ax.set_title(title or "hopper: share of each case's runs (the push and its perturbed copies) without a fall")
    fig.colorbar(image, ax=ax, label="success rate")
    return save_figure(fig, path)
