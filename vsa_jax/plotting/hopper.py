"""Figures of the hopper experiment (R9-R11): the optimised cycle, runs of the feedback
controllers on the event-based simulator (forward velocity, body height, leg and body
angles, commands and stiffnesses over time, pushes marked) and stick-figure sequences."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..models import hopper as hp
from . import save_figure


def _mark_pushes(axes, push):
    if push is None:
        return
    for ax in axes:
        for t0, dur, f in push:
            ax.axvspan(t0, t0 + dur, color="tab:red" if f > 0 else "tab:purple", alpha=0.25, lw=0)


def _states_panels(axes, t, x, label=None, style="-"):
    deg = np.rad2deg
    axes[0].plot(t, x[:, 5], style, label=label)
    axes[0].set_ylabel("forward velocity x' (m/s)")
    axes[1].plot(t, x[:, 1], style, label=label)
    axes[1].set_ylabel("body height y (m)")
    axes[2].plot(t, deg(x[:, 2]), style, label=None if label is None else f"leg theta {label}")
    axes[2].plot(t, deg(x[:, 3]), "--" if style == "-" else ":",
                 label=None if label is None else f"body phi {label}")
    axes[2].set_ylabel("angles (deg)")


def _controls_panels(axes, t, u, label=None, style="-"):
    names = ("hip torque u1 (N m)", "leg force u2 (N)", "hip stiffness u3 (N m/rad)",
             "leg stiffness u4 (N/m)")
    for i, ax in enumerate(axes):
        ax.step(t, u[:, i], style, where="post", label=label)
        ax.set_ylabel(names[i])


def plot_cycle(path, problem, solution, params: hp.HopperParams, ind=None):
    """The optimised cycle: states and commands of the joint plan (and the individual
    plan, ``ind`` = (flight Solution, stance Solution), dashed), touch-down marked."""
    t = problem.time_grid(np.asarray(solution.durations))
    x, u = np.asarray(solution.x), np.asarray(solution.u)
    fig, axes = plt.subplots(7, 1, figsize=(8, 15), sharex=True)
    _states_panels(axes[:3], t, x, "joint")
    _controls_panels(axes[3:], t[:-1], u, "joint")
    T1 = float(solution.durations[0])
    if ind is not None:
        fl, st = ind
        t1 = float(fl.durations[0])
        ti = np.concatenate([np.linspace(0, t1, fl.x.shape[0]),
                             t1 + np.linspace(0, float(st.durations[0]), st.x.shape[0])])
        xi = np.concatenate([np.asarray(fl.x), np.asarray(st.x)])
        ui = np.concatenate([np.asarray(fl.u), np.asarray(st.u)])
        tu = np.concatenate([ti[: fl.u.shape[0]], ti[fl.x.shape[0]: fl.x.shape[0] + st.u.shape[0]]])
        _states_panels(axes[:3], ti, xi, "individual", style=":")
        _controls_panels(axes[3:], tu, ui, "individual", style=":")
    for ax in axes:
        ax.axvline(T1, color="k", lw=0.6)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=7)
    axes[-1].set_xlabel("time from lift-off (s); vertical line: touch-down")
    fig.suptitle("one hopping cycle (lift-off to lift-off)")
    return save_figure(fig, path)


def plot_simulation(path, sim, params: hp.HopperParams, push=None, title=""):
    """States and applied commands of an event-based run; stance shaded grey, pushes red
    (forward) / purple (backward)."""
    t, x, u = np.asarray(sim.t), np.asarray(sim.x), np.asarray(sim.u)
    mode = np.asarray(sim.mode)
    fig, axes = plt.subplots(7, 1, figsize=(10, 15), sharex=True)
    _states_panels(axes[:3], t, x)
    _controls_panels(axes[3:], t[:-1], u)
    stance = mode[:-1] == hp.STANCE
    for ax in axes:
        ax.fill_between(t[:-1], 0, 1, where=stance, transform=ax.get_xaxis_transform(),
                        color="0.85", lw=0)
        ax.grid(alpha=0.3)
    _mark_pushes(axes, push)
    if bool(sim.fallen):
        for ax in axes:
            ax.axvline(float(sim.fall_time), color="r", lw=1.0)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{title}: {int(sim.n_hops)} hops" + (", fell" if bool(sim.fallen) else ""))
    return save_figure(fig, path, dpi=100)


def plot_sticks(path, sim, params: hp.HopperParams, push=None, t_max=3.0, every=0.04):
    """Stick-figure hopping sequence: body (a bar along phi), leg to the foot, every
    ``every`` seconds up to ``t_max``; frames under a push drawn in red/purple."""
    t, x = np.asarray(sim.t), np.asarray(sim.x)
    k_end = np.searchsorted(t, t_max)
    if bool(sim.fallen):
        k_end = min(k_end, int(np.searchsorted(t, float(sim.fall_time))) + 1)
    stride = max(1, int(round(every / (t[1] - t[0]))))
    ks = np.arange(0, max(k_end, 1), stride)
    fig, ax = plt.subplots(figsize=(14, 3.5))
    body_half = 0.15
    for k in ks:
        xs = x[k]
        foot = np.array([xs[0] + xs[4] * np.sin(xs[2]), xs[1] - xs[4] * np.cos(xs[2])])
        color = "tab:blue" if int(sim.mode[k]) == hp.FLIGHT else "tab:green"
        if push is not None:
            for t0, dur, f in push:
                if t0 <= t[k] < t0 + dur + every:
                    color = "tab:red" if f > 0 else "tab:purple"
        ax.plot([xs[0], foot[0]], [xs[1], foot[1]], color=color, lw=1.2, alpha=0.8)
        bx = body_half * np.cos(xs[3])
        by = body_half * np.sin(xs[3])
        ax.plot([xs[0] - bx, xs[0] + bx], [xs[1] - by, xs[1] + by], color="k", lw=2.0, alpha=0.7)
    ax.plot(x[:k_end, 0], x[:k_end, 1], color="0.6", lw=0.6)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"hopping sequence, first {t[min(k_end, len(t) - 1)]:.1f} s "
                 "(leg blue in flight, green in stance; pushes red/purple)")
    return save_figure(fig, path, dpi=100)
