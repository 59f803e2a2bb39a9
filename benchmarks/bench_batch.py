"""Batched multi-start throughput: ``solve_batch``'s "vmap" and "map" strategies (issue 8).

Solves B = 1, 8, 32, 128 random starts (``random_initial_controls``, amplitude 0.1 N m
around u = 0) of the unconstrained acrobot benchmark (vsa_jax.models.acrobot, N = 800,
max_iter 100) with each strategy on all local devices and reports solves per second, the
iterations the members needed (mean and max: a vmapped while loop runs to the max), and
whether each member's controls equal its single solve bit for bit. Timings: best of
--repeats calls after a compile-and-warm-up call, ``block_until_ready``.

On a CPU, split the host into one device per core to shard the batch over the cores:

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/bench_batch.py
    python benchmarks/bench_batch.py [--out results/bench_batch.json] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from vsa_jax.ilqr import ILQROptions, solve
from vsa_jax.models import acrobot
from vsa_jax.multistart import random_initial_controls, solve_batch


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
            run = lambda: solve_batch(prob, x0, us, prm, T, opts, strategy=strategy)  # noqa: E731
            res = run()
            jax.block_until_ready(res.solutions)
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(run().solutions)
                times.append(time.perf_counter() - t0)
            if singles is None:  # every member's own solve, for the bit comparison
                singles = np.stack([np.asarray(solve(prob, x0, us[i], prm, T, opts).u) for i in range(B)])
            its = np.asarray(res.solutions.iterations)
            row = {"B": B, "strategy": strategy, "devices": jax.local_device_count(), "seconds": min(times),
                   "solves_per_s": B / min(times), "iterations_mean": float(its.mean()),
                   "iterations_max": int(its.max()),
                   "bit_identical_to_single": bool(np.array_equal(np.asarray(res.solutions.u), singles))}
            rows.append(row)
            print(f"{B:4d} {strategy:8s} {row['seconds']:8.3f} {row['solves_per_s']:9.1f} "
                  f"{row['iterations_mean']:8.1f} {row['iterations_max']:7d}  {row['bit_identical_to_single']}",
                  flush=True)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"jax": jax.__version__, "device": str(jax.devices()[0]),
                               "devices": jax.local_device_count(), "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
