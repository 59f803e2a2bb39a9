"""Scaling of the hybrid iLQR with the horizon: the acrobot swing-up
(``vsa_jax.models.acrobot``, |u| <= 5 N m, dt = 1 ms) at N = 200, 400, 800, 1600.

Reports compile time, one linearisation, one backward pass, one forward pass with line
search, and the full solve (median after warm-up, ``block_until_ready``), for single and
multiple shooting (``ILQROptions.shooting``; by default both, from the same start: u = 0
and its rollout; ``--x0-guess`` starts multiple shooting from x_k = x0 at every node
instead); prints a table and writes JSON.

    python benchmarks/bench_solver.py [--out results/bench_solver.json] [--steps 200 400 800 1600]
        [--shooting single multiple] [--x0-guess]
"""

import argparse
import json

import jax
import jax.numpy as jnp

import vsa_jax  # noqa: F401  (float64)
from vsa_jax.experiments.common import comparison_table, to_jsonable
from vsa_jax.experiments.speed import time_problem
from vsa_jax.ilqr import ILQROptions
from vsa_jax.io import write_text
from vsa_jax.models import acrobot


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/bench_solver.json")
    ap.add_argument("--steps", type=int, nargs="+", default=[200, 400, 800, 1600])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--shooting", nargs="+", choices=("single", "multiple"), default=["single", "multiple"])
    ap.add_argument("--x0-guess", action="store_true",
                    help="start multiple shooting from the state guess x_k = x0 (controls zero)")
    args = ap.parse_args(argv)
    rows, out = [], []
    for n in args.steps:
        prob = acrobot.problem(True, n)
        for shooting in args.shooting:
            guess = {}
            if shooting == "multiple" and args.x0_guess:
                guess = {"x_init": jnp.tile(jnp.asarray(acrobot.X0), (n + 1, 1)), "start": "states x_k = x0, u = 0"}
            r = time_problem(f"acrobot-box-{n}", prob, acrobot.X0, jnp.zeros((n, 1)), acrobot.default_params(),
                             n * acrobot.DT, ILQROptions(max_iter=1000, shooting=shooting), bounded=True,
                             repeats=args.repeats, batch_sizes=(1,), **guess)
            out.append(r)
            rows.append((n, shooting, r["iterations"], r["cost"], r["compile_s"], r["linearize_ms"],
                         r["backward_ms"], r["forward_ms"], r["per_iteration_ms"], r["solve_s"]))
    print(comparison_table(rows, header=("N", "shooting", "iters", "cost", "compile s", "lin ms", "bw ms", "fw ms",
                                         "ms/iter", "solve s")))
    path = write_text(args.out, json.dumps(to_jsonable({"device": str(jax.devices()[0]), "jax": jax.__version__,
                                                        "rows": out}), indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
