"""solve_batch throughput in one process and in two processes joined by jax.distributed.

Three set-ups of the same CPU cores, each in fresh processes started by
``vsa_jax.distributed.launch_local`` (gloo collectives on 127.0.0.1):

- 1 process x 1 device: one device runs every member;
- 1 process x 2 devices: the batch split over two devices of one process (shard_map);
- 2 processes x 1 device: the batch split over two processes, results gathered to both.

With two cores, "2 processes x 1 device" is to be compared with "1 process x 2 devices":
both use both cores; the difference is what the processes cost (their own runtimes and
the gather of the results over TCP). Problems: the unconstrained acrobot of
benchmarks/bench_batch.py (N = 800, max_iter 100, random starts 0.1 N m around u = 0) or
the bounded pendulum swing-up of tests/test_distributed.py (N = 50, max_iter 25). Timing:
best of --repeats calls after a compile-and-warm-up call; a call ends when every process
holds the whole result; over two processes the slower process's time counts.

    python benchmarks/bench_distributed.py [--problem acrobot|pendulum] [--batches 8 32]
        [--repeats 3] [--out benchmarks/data/bench_distributed.json]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

HERE = pathlib.Path(__file__).resolve().parent
SETUPS = ((1, 1), (1, 2), (2, 1))  # (processes, devices per process)


def _problem(name: str):
    import jax.numpy as jnp
    import numpy as np

    from vsa_jax import HybridProblem, ILQROptions, Phase

    if name == "acrobot":
        from vsa_jax.models import acrobot

        prob = acrobot.problem(False)
        N = acrobot.NUM_STEPS
        return (prob, acrobot.X0, acrobot.default_params(), jnp.array([N * acrobot.DT]),
                ILQROptions(max_iter=100), {"centre": np.zeros((N, 1)), "amplitude": 0.1})
    if name == "pendulum":
        def pendulum(x, u, p):
            return jnp.array([x[1], -9.81 * jnp.sin(x[0]) - 0.1 * x[1] + u[0]])

        prob = HybridProblem((Phase(pendulum, 50, lambda x, u, p: 1e-2 * u @ u, -4.0, 4.0),),
                             lambda x, p: 100.0 * ((x[0] - p["target"]) ** 2 + 0.1 * x[1] ** 2), 2, 1)
        return (prob, jnp.zeros(2), {"target": jnp.asarray(np.pi)}, 2.5, ILQROptions(max_iter=25),
                {"amplitude": 3.0})
    raise ValueError(f"problem must be 'acrobot' or 'pendulum', got {name!r}")


def measure(problem: str, batches, repeats: int) -> dict:
    """Runs in every process of a set-up: best seconds per batch size."""
    import jax

    from vsa_jax import random_initial_controls, solve_batch

    prob, x0, params, durations, options, init = _problem(problem)
    seconds, iterations = {}, {}
    for B in batches:
        us = random_initial_controls(0, B, prob, **init)
        run = lambda: solve_batch(prob, x0, us, params, durations, options=options)  # noqa: E731
        res = run()  # compile and warm up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run().solutions)
            times.append(time.perf_counter() - t0)
        seconds[B] = min(times)
        iterations[B] = float(res.solutions.iterations.mean())
    return {"processes": jax.process_count(), "devices": len(jax.devices()), "seconds": seconds,
            "iterations_mean": iterations}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="acrobot", choices=("acrobot", "pendulum"))
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds per set-up")
    ap.add_argument("--out", default=str(HERE / "data" / "bench_distributed.json"))
    args = ap.parse_args(argv)

    import jax

    from vsa_jax import distributed, io

    env = {"PYTHONPATH": os.pathsep.join(p for p in (str(HERE), os.environ.get("PYTHONPATH")) if p)}
    rows = []
    print(f"{args.problem}: {'set-up':24s} {'B':>4s} {'seconds':>8s} {'solves/s':>9s} {'its mean':>8s}")
    for processes, per in SETUPS:
        results = distributed.launch_local(processes, "bench_distributed:measure",
                                           (args.problem, args.batches, args.repeats),
                                           devices_per_process=per, timeout=args.timeout, env=env)
        for B in args.batches:
            seconds = max(r["seconds"][B] for r in results)
            row = {"problem": args.problem, "processes": processes, "devices_per_process": per, "B": B,
                   "seconds": seconds, "solves_per_s": B / seconds,
                   "iterations_mean": results[0]["iterations_mean"][B]}
            rows.append(row)
            label = f"{processes} process(es) x {per} device(s)"
            print(f"{'':{len(args.problem) + 1}s} {label:24s} {B:4d} {seconds:8.3f} {row['solves_per_s']:9.1f} "
                  f"{row['iterations_mean']:8.1f}", flush=True)
    io.write_text(args.out, json.dumps({"jax": jax.__version__, "cpu_count": os.cpu_count(),
                                        "repeats": args.repeats, "rows": rows}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
