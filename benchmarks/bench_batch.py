"""Batched multi-start throughput: ``solve_batch``'s "vmap" and "map" strategies.

Solves B = 1, 8, 32, 128 random starts (``random_initial_controls``, amplitude 0.1 N m
around u = 0) of the unconstrained acrobot benchmark (vsa_jax.models.acrobot, N = 800,
max_iter 100) with each strategy on all local devices and reports solves per second, the
iterations the members needed (mean and max: a vmapped while loop runs to the max), and
whether each member's controls equal its single solve bit for bit. Timings: best of
--repeats calls after a compile-and-warm-up call, ``block_until_ready``.

Then the ceiling of what batching can gain per core here: the acrobot's semi-implicit Euler
step written out by hand on structure-of-arrays states (one (R,) vector per state
component, so every operation is one vectorisable loop over R rollouts), scanned over the
800 steps, in nanoseconds per rollout-step for R = 1 ... 1024, and XLA:CPU's jnp.sin
throughput on 2^20 elements (four sines/cosines per step).

On a CPU, split the host into one device per core to shard the batch over the cores:

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/bench_batch.py
    python benchmarks/bench_batch.py [--out results/bench_batch.json] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from vsa_jax.ilqr import ILQROptions, solve
from vsa_jax.io import write_text
from vsa_jax.models import acrobot
from vsa_jax.multistart import random_initial_controls, solve_batch


def _best(fn, repeats):
    """Best of ``repeats`` timed calls (the caller has compiled and warmed up ``fn``)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def vectorisation_ceiling(repeats: int) -> dict:
    """ns per rollout-step of a hand-vectorised acrobot rollout, and ns per jnp.sin element."""
    robot, dt, N = acrobot.default_params()["robot"], acrobot.DT, acrobot.NUM_STEPS
    m, inertia, l, lc, g = robot.links.m, robot.links.I, robot.links.l, robot.links.lc, robot.g

    def step(x, u):  # models.acrobot.dynamics + SemiImplicitEuler, one (R,) array per component
        q1, q2, w1, w2 = x
        c2, s2, s1, s12 = jnp.cos(q2), jnp.sin(q2), jnp.sin(q1), jnp.sin(q1 + q2)
        m22 = inertia[1] + m[1] * lc[1] ** 2
        m12 = m22 + m[1] * l[0] * lc[1] * c2
        m11 = inertia[0] + m[0] * lc[0] ** 2 + m22 + m[1] * (l[0] ** 2 + 2 * l[0] * lc[1] * c2)
        h = m[1] * l[0] * lc[1] * s2
        r1 = h * (2 * w1 * w2 + w2 ** 2) - g * ((m[0] * lc[0] + m[1] * l[0]) * s1 + m[1] * lc[1] * s12)
        r2 = u - h * w1 ** 2 - g * m[1] * lc[1] * s12
        det = m11 * m22 - m12 ** 2
        w1n = w1 + dt * (m22 * r1 - m12 * r2) / det
        w2n = w2 + dt * (m11 * r2 - m12 * r1) / det
        return (q1 + dt * w1n, q2 + dt * w2n, w1n, w2n)

    @jax.jit
    def rollout(x0, u):
        return jax.lax.scan(lambda x, uk: (step(x, uk), x[0]), x0, u)[1]

    per_step = {}
    for R in (1, 8, 128, 1024):
        x0 = tuple(jnp.full((R,), float(v)) for v in acrobot.X0)
        u = 0.01 * jnp.broadcast_to(jnp.arange(R, dtype=jnp.float64), (N, R))
        jax.block_until_ready(rollout(x0, u))
        per_step[R] = 1e9 * _best(lambda: rollout(x0, u), max(repeats, 3)) / (N * R)
    z = jnp.linspace(0.0, 1.0, 1 << 20)
    sin = jax.jit(jnp.sin)
    jax.block_until_ready(sin(z))
    sin_ns = 1e9 * _best(lambda: sin(z), max(repeats, 3)) / z.size
    print("hand-vectorised acrobot rollout, ns per rollout-step: "
          + ", ".join(f"R = {R}: {t:.1f}" for R, t in per_step.items()) + f"; jnp.sin {sin_ns:.2f} ns/element")
    return {"rollout_ns_per_step": {str(R): t for R, t in per_step.items()}, "sin_ns_per_element": sin_ns}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/bench_batch.json")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32, 128])
    args = ap.parse_args(argv)
    prob, prm, x0 = acrobot.problem(False), acrobot.default_params(), acrobot.X0
    N, T = acrobot.NUM_STEPS, jnp.array([acrobot.NUM_STEPS * acrobot.DT])
    opts = ILQROptions(max_iter=100)
    rows = []
    print(f"{jax.local_device_count()} device(s): {jax.local_devices()}")
    print(f"{'B':>4s} {'strategy':8s} {'seconds':>8s} {'solves/s':>9s} {'its mean':>8s} {'its max':>7s}  same bits as single")
    for B in args.batches:
        us = random_initial_controls(0, B, prob, centre=np.zeros((N, 1)), amplitude=0.1)
        singles = None
        for strategy in ("vmap", "map"):
            run = lambda: solve_batch(prob, x0, us, prm, T, options=opts, strategy=strategy)  # noqa: E731
            res = run()
            jax.block_until_ready(res.solutions)
            seconds = _best(lambda: run().solutions, args.repeats)
            if singles is None:  # every member's own solve, for the bit comparison
                singles = np.stack([np.asarray(solve(prob, x0, us[i], prm, T, options=opts).u) for i in range(B)])
            its = np.asarray(res.solutions.iterations)
            row = {"B": B, "strategy": strategy, "devices": jax.local_device_count(), "seconds": seconds,
                   "solves_per_s": B / seconds, "iterations_mean": float(its.mean()),
                   "iterations_max": int(its.max()),
                   "bit_identical_to_single": bool(np.array_equal(np.asarray(res.solutions.u), singles))}
            rows.append(row)
            print(f"{B:4d} {strategy:8s} {row['seconds']:8.3f} {row['solves_per_s']:9.1f} "
                  f"{row['iterations_mean']:8.1f} {row['iterations_max']:7d}  {row['bit_identical_to_single']}",
                  flush=True)
    ceiling = vectorisation_ceiling(args.repeats)
    out = write_text(args.out, json.dumps({"jax": jax.__version__, "device": str(jax.devices()[0]),
                                           "devices": jax.local_device_count(), "rows": rows,
                                           "ceiling": ceiling}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
