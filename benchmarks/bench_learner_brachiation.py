"""The learner benchmark of bench_learner.py on brachiation data (10 inputs, 2 outputs).

Data: swings of the brachiating robot from d_L = 0.42 m to bars d_R in {0.40, 0.43, 0.46, 0.49,
0.52} m, N = 500 steps over T = 0.806 s. For each bar the analytic model's iLQR plan (100 iterations
at most, from a u1 ramp) is executed
closed loop, u_bar + noise + L (x - x_bar), on the "true" plant (link 1 of Table 6.1:
m1 = 1.240 kg, I1 = 0.0278 kg m^2, lc1 = 0.350 m) with smooth command noise (10 knots,
std 0.15 / 0.1 rad); inputs z = [q, q', qm, qm', u], targets the exact acceleration error
q''_true - q''_model (``ilqg_ld.training_samples`` with the experiment's ``BRACHIATION`` residual). 20 noisy trajectories per bar are the
training stream (100 x 500 = 50,000 samples = the last checkpoint, trajectories shuffled with a
fixed seed), 2 more per bar the test set (5,000 samples). Throughputs are the best of
``--repeats`` (default 2) passes; the whole benchmark takes a few minutes on 2 cores. The learner streams one trajectory (500 samples) per update;
checkpoints, timing and the printed table are those of bench_learner.py (nMSE = mean over
outputs of mean((y - y_hat)^2) / var(y) on the test set). There is no LWPR reference on this
data; the LWPR column of bench_learner.py refers to its synthetic data set.

    python benchmarks/bench_learner_brachiation.py [--out results/bench_learner_brachiation.json] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from bench_learner import timed_streams  # noqa: E402

import vsa_jax  # noqa: E402, F401
from vsa_jax.experiments import learning  # noqa: E402
from vsa_jax.ilqr import ILQROptions, solve  # noqa: E402
from vsa_jax.io import write_text  # noqa: E402
from vsa_jax.learning import ilqg_ld as ld  # noqa: E402
from vsa_jax.multistart import smooth_noise  # noqa: E402
from vsa_jax.tasks import brachiation as bt  # noqa: E402
from vsa_jax.tasks import brachiation_learning as bl  # noqa: E402

N = 500
BARS = (0.40, 0.43, 0.46, 0.49, 0.52)
TRAIN_PER_BAR, TEST_PER_BAR = 20, 2
CHECKPOINTS = (1_000, 5_000, 10_000, 20_000, 50_000)
QUICK_CHECKPOINTS = (1_000, 5_000, 10_000)


def collect(seed=0, train_per_bar=TRAIN_PER_BAR):
    """Training trajectories (shuffled) and test samples from noisy swings on the true plant."""
    rng = np.random.default_rng(seed)
    problem, x0, _ = bt.single_swing(N)
    T = jnp.array([learning.SWING_T])
    true_robot = bl.true_robot_mass()
    train, test = [], []
    u_init = np.zeros((N, 2))
    u_init[:, 0] = np.linspace(-np.pi / 2, np.pi / 2, N)
    opts = ILQROptions(max_iter=100)
    for d in BARS:
        params = bt.task_params((d,))
        true_params = dict(params, robot=bt.robots_for_phases(1, true_robot))
        sol = solve(problem, x0, u_init, params, T, options=opts)
        noise = np.stack([smooth_noise(rng, N, 10, (0.15, 0.1)) for _ in range(train_per_bar + TEST_PER_BAR)])
        xs, _, us, _ = ld.execute_noisy(problem, x0, sol.u, sol.x, sol.gains, jnp.asarray(noise), true_params, T)
        for i, (x, u) in enumerate(zip(xs, us)):
            z, y, _ = ld.training_samples(problem, bl.BRACHIATION, x, u, params, true_params)
            (train if i < train_per_bar else test).append((np.asarray(z), np.asarray(y)))
    order = rng.permutation(len(train))
    train = [train[i] for i in order]
    z_test = np.concatenate([z for z, _ in test])
    y_test = np.concatenate([y for _, y in test])
    return train, z_test, y_test


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench_learner_brachiation.json")
    parser.add_argument("--quick", action="store_true", help="10k samples, one pass")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    checkpoints = QUICK_CHECKPOINTS if args.quick else CHECKPOINTS
    repeats = 1 if args.quick else args.repeats
    t_start = t0 = time.perf_counter()
    train, z_test, y_test = collect(train_per_bar=5 if args.quick else TRAIN_PER_BAR)
    collect_s = time.perf_counter() - t0
    batches = [tuple(jax.device_put(a) for a in b) for b in train][: checkpoints[-1] // N]
    config = bl.learner_config()
    state, rows, compile_s = timed_streams(config, [z for z, _ in batches], [y for _, y in batches], z_test,
                                           y_test, checkpoints, repeats)
    head = f"{'samples':>7} | {'fields':>6} | {'nMSE':>9} | {'q1 nMSE':>9} {'q2 nMSE':>9} | {'update/s':>10} | {'pred+jac/s':>10}"
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['samples']:>7} | {r['fields']:>6} | {r['nmse']:>9.2e} | {r['nmse_per_output'][0]:>9.2e} "
              f"{r['nmse_per_output'][1]:>9.2e} | {r['update_per_s']:>10.3g} | {r['predict_jac_per_s']:>10.3g}")
    print(f"data collection {collect_s:.1f} s; compile: update {compile_s['update_s']:.1f} s, "
          f"predict+jacobian {compile_s['predict_jac_s']:.1f} s; dropped allocations {int(state.n_dropped_allocations)}")
    result = dict(benchmark="bench_learner_brachiation", data=dict(bars=BARS, steps=N, T=learning.SWING_T,
                  true_plant=bl.TABLE_6_1, train_samples=len(train) * N, test_samples=int(len(z_test)),
                  y_std=np.std(y_test, axis=0).tolist()),
                  batch_size=N, repeats=repeats, load_average=os.getloadavg(), config=json.loads(config.to_json()),
                  rows=rows, compile_s=compile_s,
                  collect_s=collect_s, machine=dict(platform=platform.platform(), cpus=os.cpu_count(),
                                                    jax=jax.__version__))
    result["wall_time_s"] = time.perf_counter() - t_start
    out = write_text(args.out, json.dumps(result, indent=2))
    print(f"wrote {out} ({result['wall_time_s']:.0f} s)")


if __name__ == "__main__":
    main()
