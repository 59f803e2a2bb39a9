"""Benchmark the local-regression learner (the LWPR stand-in) against the thesis' LWPR numbers.

Streams X_train / Y_train of benchmarks/data/residual_analytic.npz in stream order, in batches
of two trajectories (1000 samples), and reports at 1k, 5k, 10k, 20k and 50k samples:
test nMSE (mean over outputs of mean((y - y_hat)^2) / var(y) on X_test / Y_test), receptive
fields, update throughput over the segment since the previous checkpoint, and batched
prediction-with-Jacobian throughput on the 5000 test inputs, next to LWPR's numbers
(benchmarks/data/README.md).

Timing: every jitted function is compiled (and its compile time reported) and the update's
featured branch executed once before the timed stream, which starts from a fresh state; a segment is timed from its first update call to
block_until_ready on the state after its last; prediction is the best of 3 timed calls. The
stream is run --repeats times (default 3) and each segment's fastest pass is kept, because
other processes may share the CPU; the learner is deterministic, so nMSE and fields are the
same in every pass. The learner uses LocalRegressionConfig's defaults (with the data's norm_in).

Roofline: after the table the benchmark measures this machine's practical rates (the update's
statistics GEMM, (d + o) x batch times its transpose, d = 66 features; a 2000^3 DGEMM; the
round trip of a trivial jitted call on a donated learner state, the fixed cost of any update)
and prints per checkpoint the update's flop count per sample (``update_flops``), the time per
call that the 100 x LWPR target allows and the flop rate it would need, next to the achieved
one: where the needed rate exceeds the machine's GEMM rate, or the allowed time per call the
fixed cost of a call, the target is out of reach on this CPU.

    python benchmarks/bench_learner.py [--out results/bench_learner.json] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

# Avoid an XLA CPU scheduler deadlock on 2-core machines with LAPACK calls inside loops (both
# XLA worker threads end up waiting inside LAPACK kernels); must be set before jax is imported.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import jax  # noqa: E402
import numpy as np  # noqa: E402

import vsa_jax  # noqa: E402, F401  (enables float64)
from vsa_jax.io import write_text  # noqa: E402
from vsa_jax.learning import local_regression as lr  # noqa: E402

DATA = pathlib.Path(__file__).parent / "data" / "residual_analytic.npz"
BATCH = 1000
CHECKPOINTS = (1_000, 5_000, 10_000, 20_000, 50_000)
QUICK_CHECKPOINTS = (1_000, 5_000, 10_000)
# LWPR (C library, thesis settings, one sample at a time), benchmarks/data/README.md.
LWPR = {
    1_000: dict(fields=91, nmse=0.588, update_per_s=145_800),
    5_000: dict(fields=482, nmse=0.314, update_per_s=24_600),
    10_000: dict(fields=918, nmse=0.238, update_per_s=6_000),
    20_000: dict(fields=1_765, nmse=0.192, update_per_s=2_340),
    50_000: dict(fields=4_375, nmse=0.141, update_per_s=900),
}
LWPR_PREDICT_JAC_PER_S = 700.0


def nmse(y, y_hat):
    """Mean over outputs of mean((y - y_hat)^2) / var(y)."""
    return float(np.mean(np.mean((y - y_hat) ** 2, axis=0) / np.var(y, axis=0)))


def best_time(fn, repeats=3):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def stream(config, z_batches, y_batches, x_test, y_test, checkpoints):
    """One timed pass over the stream from a fresh state; returns (state, rows)."""
    state = jax.block_until_ready(lr.init_state(config))
    rows, seen, segment_start = [], 0, 0
    for z, y in zip(z_batches, y_batches):
        if seen == segment_start:
            t0 = time.perf_counter()
        state = lr.update(state, z, y, config, donate=True)
        seen += z.shape[0]
        if seen not in checkpoints:
            continue
        jax.block_until_ready(state)
        update_s = time.perf_counter() - t0
        y_hat = np.asarray(lr.predict(state, x_test, config))
        predict_jac_s = best_time(lambda: lr.predict_with_jacobian(state, x_test, config))
        rows.append(
            dict(
                samples=seen,
                fields=state.n_fields,
                nmse=nmse(y_test, y_hat),
                nmse_per_output=(np.mean((y_test - y_hat) ** 2, axis=0) / np.var(y_test, axis=0)).tolist(),
                update_per_s=(seen - segment_start) / update_s,
                predict_jac_per_s=x_test.shape[0] / predict_jac_s,
            )
        )
        print(f"  {seen:>6} samples: nMSE {rows[-1]['nmse']:.4f}, {rows[-1]['fields']} fields", file=sys.stderr)
        segment_start = seen
    return state, rows


def timed_streams(config, z_batches, y_batches, z_test, y_test, checkpoints, repeats):
    """Compile (timed), warm up, then ``stream`` ``repeats`` times keeping each
    segment's fastest repeat. Returns (final state, rows, compile seconds)."""
    t0 = time.perf_counter()
    warm = lr.update(lr.init_state(config), z_batches[0], y_batches[0], config, donate=True)
    jax.block_until_ready(warm)
    compile_update_s = time.perf_counter() - t0
    # Also run the featured branch (enabled from the second batch on) once before timing: its
    # first execution initialises kernels (GEMM / LAPACK) and would be billed to the 5k segment.
    for z, y in zip(z_batches[1:5], y_batches[1:5]):
        warm = lr.update(warm, z, y, config, donate=True)
    jax.block_until_ready(warm)
    t0 = time.perf_counter()
    jax.block_until_ready(lr.predict_with_jacobian(warm, z_test, config))
    compile_predict_s = time.perf_counter() - t0
    jax.block_until_ready(lr.predict(warm, z_test, config))

    rows = None
    for _ in range(repeats):
        state, run_rows = stream(config, z_batches, y_batches, z_test, y_test, checkpoints)
        if rows is None:
            rows = run_rows
            continue
        # Other processes share this CPU: keep each segment's fastest repeat.
        for row, again in zip(rows, run_rows):
            assert row["nmse"] == again["nmse"], "the learner is not deterministic"
            for key in ("update_per_s", "predict_jac_per_s"):
                row[key] = max(row[key], again[key])
    return state, rows, dict(update_s=compile_update_s, predict_jac_s=compile_predict_s)


def run(checkpoints, repeats):
    data = np.load(DATA)
    config = lr.LocalRegressionConfig(norm_in=tuple(float(v) for v in data["norm_in"]))
    n_total = checkpoints[-1]
    z_batches = [jax.device_put(data["X_train"][i : i + BATCH]) for i in range(0, n_total, BATCH)]
    y_batches = [jax.device_put(data["Y_train"][i : i + BATCH]) for i in range(0, n_total, BATCH)]
    x_test, y_test = jax.device_put(data["X_test"]), data["Y_test"]

    state, rows, compile_s = timed_streams(config, z_batches, y_batches, x_test, y_test, checkpoints, repeats)
    assert int(state.n_dropped_allocations) == 0, "capacity exceeded: raise max_fields"
    return config, rows, compile_s


def update_flops(config, batch, featured=True, fields=1):
    """Floating-point operations of one update on ``batch`` samples (multiply-add = 2 flops).

    Per field and sample: the statistics GEMM X X' with X = sqrt(w) [phi; y] ((d + o) rows,
    d = 1 + n_in + m features, or 1 + n_in before the warm-up), the feature map A V
    (2 (d + o)(1 + n_in + n_out)) and the activation D' u (2 n_in^2); per field and batch a
    Cholesky factorisation (d^3 / 3) and two triangular solves (2 d^2 n_out). Allocation,
    elementwise work and the prediction are not counted (a lower bound on the work).
    """
    n, o = config.n_in, config.n_out
    d = config.n_features if featured else 1 + n
    per_sample = 2 * (d + o) ** 2 + 2 * (d + o) * (1 + n + o) + 2 * n * n
    per_batch = d**3 / 3 + 2 * d * d * o
    return fields * (batch * per_sample + per_batch)


def machine_rates(config, batch, repeats=200):
    """Practical rates of this machine, best of ``repeats`` (jit, float64, block_until_ready):
    the statistics GEMM of one featured field ((d + o) x batch times its transpose), a large
    DGEMM (2000^3, both cores), and the round trip of a jitted call that updates a donated
    learner state trivially (the fixed cost of any update call)."""
    rng = np.random.default_rng(0)
    d = config.n_features + config.n_out
    x = jax.device_put(rng.random((d, batch)))
    gram = jax.jit(lambda x: x @ x.T)
    t_gram = best_time(lambda: gram(x), repeats)
    big = jax.device_put(rng.random((2000, 2000)))
    matmul = jax.jit(lambda a: a @ a)
    t_big = best_time(lambda: matmul(big), 5)
    step = jax.jit(lambda s: s._replace(n_seen=s.n_seen + 1), donate_argnums=0)
    state = jax.block_until_ready(step(lr.init_state(config)))
    t_call = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(step(state))
        t_call = min(t_call, time.perf_counter() - t0)
    return dict(stat_gemm_shape=[d, batch, d], stat_gemm_gflops=2 * d * d * batch / t_gram / 1e9,
                stat_gemm_us=t_gram * 1e6, dgemm_2000_gflops=2 * 2000**3 / t_big / 1e9,
                trivial_update_call_us=t_call * 1e6)


def roofline(config, rows):
    """Per checkpoint: the flop rate the 100 x LWPR update target needs, next to the measured ones.

    The first segment is a single call on an empty learner (features not yet enabled: linear
    statistics), so its floor is the fixed cost of a call; later segments are featured
    batches of one field each (the fields in use on this data set).
    """
    out, prev = [], 0
    for row in rows:
        first = prev == 0
        calls = (row["samples"] - prev) // BATCH
        flops = calls * update_flops(config, BATCH, featured=not first, fields=row["fields"])
        need_per_s = 100 * LWPR[row["samples"]]["update_per_s"]
        budget_s = (row["samples"] - prev) / need_per_s
        out.append(dict(samples=row["samples"], flops_per_sample=flops / (row["samples"] - prev),
                        target_per_s=need_per_s, budget_us_per_call=budget_s / calls * 1e6,
                        needed_gflops=flops / budget_s / 1e9, achieved_gflops=flops * row["update_per_s"]
                        / (row["samples"] - prev) / 1e9))
        prev = row["samples"]
    return out


def print_roofline(roof, rates):
    print(f"machine: statistics GEMM {rates['stat_gemm_shape']} {rates['stat_gemm_gflops']:.1f} GF/s "
          f"({rates['stat_gemm_us']:.0f} us), DGEMM 2000^3 {rates['dgemm_2000_gflops']:.1f} GF/s, "
          f"trivial donated-state call {rates['trivial_update_call_us']:.0f} us (best)")
    print(f"{'samples':>7} | {'flop/sample':>11} | {'target/s':>9} | {'us/call allowed':>15} | "
          f"{'GF/s needed':>11} | {'GF/s achieved':>13}")
    for r in roof:
        print(f"{r['samples']:>7} | {r['flops_per_sample']:>11.0f} | {r['target_per_s']:>9.3g} | "
              f"{r['budget_us_per_call']:>15.0f} | {r['needed_gflops']:>11.1f} | {r['achieved_gflops']:>13.1f}")


def targets_met(rows):
    met = {}
    for row in rows:
        ref = LWPR[row["samples"]]
        met[row["samples"]] = dict(
            nmse=row["nmse"] <= 0.5 * ref["nmse"],
            update=row["update_per_s"] >= 100 * ref["update_per_s"],
            predict_jac=row["predict_jac_per_s"] >= 100 * LWPR_PREDICT_JAC_PER_S,
        )
    return met


def print_table(rows, met, compile_s):
    head = (
        f"{'samples':>7} | {'fields':>6} {'LWPR':>5} | {'nMSE':>7} {'LWPR':>6} {'ratio':>6} | "
        f"{'update/s':>10} {'LWPR':>7} {'x':>6} | {'pred+jac/s':>10} {'x LWPR':>7} | targets"
    )
    print(head)
    print("-" * len(head))
    for row in rows:
        ref, ok = LWPR[row["samples"]], met[row["samples"]]
        print(
            f"{row['samples']:>7} | {row['fields']:>6} {ref['fields']:>5} | "
            f"{row['nmse']:>7.4f} {ref['nmse']:>6.3f} {row['nmse'] / ref['nmse']:>6.3f} | "
            f"{row['update_per_s']:>10.3g} {ref['update_per_s']:>7} {row['update_per_s'] / ref['update_per_s']:>6.0f} | "
            f"{row['predict_jac_per_s']:>10.3g} {row['predict_jac_per_s'] / LWPR_PREDICT_JAC_PER_S:>7.0f} | "
            + ("ok" if all(ok.values()) else "MISSED " + ",".join(k for k, v in ok.items() if not v))
        )
    print(
        f"compile: update {compile_s['update_s']:.1f} s, predict+jacobian {compile_s['predict_jac_s']:.1f} s; "
        "targets: nMSE <= LWPR / 2, throughputs >= 100 x LWPR"
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/bench_learner.json", help="JSON output path")
    parser.add_argument("--quick", action="store_true", help="stop at 10k samples, one pass")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes (best segment kept)")
    args = parser.parse_args(argv)
    load_start = os.getloadavg()
    if args.quick:
        config, rows, compile_s = run(QUICK_CHECKPOINTS, repeats=1)
    else:
        config, rows, compile_s = run(CHECKPOINTS, repeats=args.repeats)
    met = targets_met(rows)
    print_table(rows, met, compile_s)
    rates = machine_rates(config, BATCH)
    roof = roofline(config, rows)
    print_roofline(roof, rates)
    result = dict(
        benchmark="bench_learner",
        batch_size=BATCH,
        repeats=1 if args.quick else args.repeats,
        load_average=load_start,
        config=json.loads(config.to_json()),
        rows=rows,
        lwpr=[dict(samples=k, **v) for k, v in LWPR.items()],
        lwpr_predict_jac_per_s=LWPR_PREDICT_JAC_PER_S,
        targets_met={str(k): v for k, v in met.items()},
        machine_rates=rates,
        roofline=roof,
        load_average_end=os.getloadavg(),
        compile_s=compile_s,
        machine=dict(platform=platform.platform(), cpus=os.cpu_count(), jax=jax.__version__, device=str(jax.devices()[0])),
    )
    out = write_text(args.out, json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
