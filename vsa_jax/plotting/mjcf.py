"""Figures of ``vsa-bench mjcf`` (the two-link reach with MJX dynamics and by hand) and
``vsa-bench mjcf-contact`` (the planar leg in contact).

"""

from __future__ import annotations

import matplotlib.pyplot as plt

from . import save_figure

_STYLE = {"mjx": {"ls": "-", "lw": 2.0, "alpha": 0.6}, "hand": {"ls": "--", "lw": 1.0}}


def reach_figure(trajectories: dict, target, path):
    """Joint angles with the target, and the servo commands, of every backend.

    ``trajectories`` maps a backend ("mjx", "hand") to ``t`` (N+1,) in s, ``x`` (N+1, 12)
    and ``u`` (N, 4), the layout of :func:`vsa_jax.models.mjcf.from_mjcf` (joint angles,
    joint velocities, motor angles, motor velocities; servo commands per joint)."""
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


def contact_figure(curves: dict, path):
    """``vsa-bench mjcf-contact``: per task (a key of ``curves``, each with ``t`` (N+1,) in
    s, ``x`` (N+1, 6), ``u`` (N, 2), ``force`` (N,) N, ``clearance`` (N+1,) m, ``switches``
    (phase switch times, s) and ``target`` (the hip's target height, m)): the hip's height,
    the foot's clearance, the normal contact force and the torques."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    (height, clearance), (force, torque) = axes
    for i, (case, c) in enumerate(curves.items()):
        color = f"C{i}"
        height.plot(c["t"], c["x"][:, 0], color=color, label=case)
        height.axhline(c["target"], color=color, lw=0.6, ls=":")
        clearance.plot(c["t"], 1e3 * c["clearance"], color=color, label=case)
        force.plot(c["t"][:-1], c["force"], color=color, label=case)
        for j, (joint, ls) in enumerate((("hip", "-"), ("knee", "--"))):
            torque.plot(c["t"][:-1], c["u"][:, j], color=color, ls=ls, label=f"{case} {joint}")
        for ax in axes.flat:
            for t_switch in c["switches"]:
                ax.axvline(t_switch, color=color, lw=0.6, ls="-.")
    clearance.axhline(0.0, color="k", lw=0.6)
    titles = (("hip height (dotted: targets)", "hip_z (m)"),
              ("foot clearance (< 0: in the plane)", "clearance (mm)"),
              ("normal contact force (MuJoCo C, 1 solver iteration)", "force (N)"),
              ("joint torques (dashed: knee)", "torque (N m)"))
    for ax, (title, label) in zip(axes.flat, titles):
        ax.set_title(title, fontsize=10)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("t (s)  (dash-dot: stance-flight switch)")
    fig.suptitle("planar leg in MuJoCo's soft contact: push-off, and a jump in one phase and in two")
    fig.tight_layout()
    return save_figure(fig, path)
