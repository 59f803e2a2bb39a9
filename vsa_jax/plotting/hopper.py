"""Figures of the hopper experiment (R9-R11): the optimised cycle, runs of the feedback
controllers on the event-based simulator (forward velocity, body height, leg and body
angles, commands and stiffnesses over time, pushes marked) and stick-figure sequences."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch

from ..joining import time_grid
from ..models import hopper as hp
from . import save_figure

COMMANDS = ("hip torque u1 (N m)", "leg force u2 (N)", "hip stiffness u3 (N m/rad)", "leg stiffness u4 (N/m)")


def _push_color(force: float) -> str:
    return "tab:red" if force > 0 else "tab:purple"


def mark_pushes(axes, push) -> list:
    """Shade the pushes (rows t_start, duration, force) on every axis of ``axes``; returns
    their legend handles."""
    if push is None:
        return []
    for ax in axes:
        for t0, dur, f in push:
            ax.axvspan(t0, t0 + dur, color=_push_color(f), alpha=0.25, lw=0)
    return [Patch(color=_push_color(f), alpha=0.25, label=f"push {f:+.0f} N at {t0:g} s") for t0, _, f in push]


def _states_panels(axes, t, x, label="", style="-"):
    """Forward velocity, body height, leg and body angles."""
    sep = " " if label else ""
    axes[0].plot(t, x[:, 5], style, label=label or None)
    axes[0].set_ylabel("forward velocity x' (m/s)")
    axes[1].plot(t, x[:, 1], style, label=label or None)
    axes[1].set_ylabel("body height y (m)")
    axes[2].plot(t, np.rad2deg(x[:, 2]), style, label=f"leg theta{sep}{label}")
    axes[2].plot(t, np.rad2deg(x[:, 3]), "--" if style == "-" else ":", label=f"body phi{sep}{label}")
    axes[2].set_ylabel("angles (deg)")


def _controls_panels(axes, t, u, label="", style="-"):
    for i, ax in enumerate(axes):
        ax.step(t, u[:, i], style, where="post", label=label or None)
        ax.set_ylabel(COMMANDS[i])


def plot_cycle(path, *, steps, joint, individual=None):
    """The optimised cycle: states and commands of the joint plan (and the individual
    plan, dotted), both in the cycle's layout (``steps`` = (N_flight, N_stance));
    touch-down marked."""
    fig, axes = plt.subplots(7, 1, figsize=(8, 15), sharex=True)
    for plan, label, style in ((joint, "joint", "-"), (individual, "individual", ":")):
        if plan is None:
            continue
        t = time_grid(steps, plan.durations)
        _states_panels(axes[:3], t, np.asarray(plan.x), label, style)
        _controls_panels(axes[3:], t[:-1], np.asarray(plan.u), label, style)
        axes[0].axvline(float(plan.durations[0]), color="k", lw=0.6, ls=style, label=f"touch-down ({label})")
    for ax in axes[1:]:
        ax.axvline(float(joint.durations[0]), color="k", lw=0.6)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=7)
    axes[-1].set_xlabel("time from lift-off (s); vertical line: the joint plan's touch-down")
    fig.suptitle("one hopping cycle (lift-off to lift-off)")
    return save_figure(fig, path)


def plot_simulation(path, *, sim, push=None, title=""):
    """States and applied commands of an event-based run; stance shaded grey, pushes red
    (forward) / purple (backward), a fall marked by a red line."""
    t, x, u = np.asarray(sim.t), np.asarray(sim.x), np.asarray(sim.u)
    fig, axes = plt.subplots(7, 1, figsize=(10, 15), sharex=True)
    _states_panels(axes[:3], t, x)
    _controls_panels(axes[3:], t[:-1], u)
    stance = np.asarray(sim.mode)[:-1] == hp.STANCE
    for ax in axes:
        ax.fill_between(t[:-1], 0, 1, where=stance, transform=ax.get_xaxis_transform(), color="0.85", lw=0)
        ax.grid(alpha=0.3)
    handles = [Patch(color="0.85", label="stance")] + mark_pushes(axes, push)
    if bool(sim.fallen):
        for ax in axes:
            ax.axvline(float(sim.fall_time), color="r", lw=1.0)
        handles.append(plt.Line2D([], [], color="r", lw=1.0, label="fall"))
    axes[0].legend(handles=handles, fontsize=8, loc="upper right")
    axes[2].legend(fontsize=8, loc="upper left")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{title}: {int(sim.n_hops)} hops" + (", fell" if bool(sim.fallen) else ""))
    return save_figure(fig, path, dpi=100)


def plot_sticks(path, *, sim, push=None, t_max=3.0, every=0.04):
    """Stick-figure hopping sequence: body (a bar along phi), leg to the foot, every
    ``every`` seconds up to ``t_max``; frames under a push drawn in red/purple."""
    t, x = np.asarray(sim.t), np.asarray(sim.x)
    k_end = np.searchsorted(t, t_max)
    if bool(sim.fallen):
        k_end = min(k_end, int(np.searchsorted(t, float(sim.fall_time))) + 1)
    stride = max(1, int(round(every / (t[1] - t[0]))))
    fig, ax = plt.subplots(figsize=(14, 3.5))
    body_half = 0.15
    for k in np.arange(0, max(k_end, 1), stride):
        xs = x[k]
        foot = np.array([xs[0] + xs[4] * np.sin(xs[2]), xs[1] - xs[4] * np.cos(xs[2])])
        color = "tab:blue" if int(sim.mode[k]) == hp.FLIGHT else "tab:green"
        for t0, dur, f in push or ():
            if t0 <= t[k] < t0 + dur + every:
                color = _push_color(f)
        ax.plot([xs[0], foot[0]], [xs[1], foot[1]], color=color, lw=1.2, alpha=0.8)
        bx, by = body_half * np.cos(xs[3]), body_half * np.sin(xs[3])
        ax.plot([xs[0] - bx, xs[0] + bx], [xs[1] - by, xs[1] + by], color="k", lw=2.0, alpha=0.7)
    ax.plot(x[:k_end, 0], x[:k_end, 1], color="0.6", lw=0.6, label="hip path")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(handles=[plt.Line2D([], [], color=c, label=lab) for c, lab in
                       (("tab:blue", "leg in flight"), ("tab:green", "leg in stance"), ("k", "body"),
                        ("0.6", "hip path"))] + _push_handles(push),
              fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=6)
    ax.set_title(f"hopping sequence, first {t[min(k_end, len(t) - 1)]:.1f} s")
    return save_figure(fig, path, dpi=100)


def _push_handles(push) -> list:
    return [plt.Line2D([], [], color=_push_color(f), label=f"under the {f:+.0f} N push") for _, _, f in push or ()]
