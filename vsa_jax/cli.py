"""`vsa-bench`: reproduce the thesis' results and time the solver.

    vsa-bench [EXPERIMENT] [--quick] [--out DIR] [--seed N]

Each experiment prints our numbers next to the thesis', writes DIR/EXPERIMENT.json and
PNG figures (and the solutions behind the numbers as .npz). Without an experiment name
the single brachiation swing (R3, R4, R6) runs: a few minutes on two CPU cores.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import time
from pathlib import Path

# name -> (module, one-line description); each module has run(out_dir, quick, seed) -> dict
EXPERIMENTS = {
    "swing": ("vsa_jax.experiments.swing", "R3, R4, R6: single brachiation swing, temporal optimisation"),
    "reach-range": ("vsa_jax.experiments.reach_range", "R5: reachable bar distances, variable vs constant stiffness"),
    "multiphase": ("vsa_jax.experiments.multiphase", "R7, R8: swing-up and two swings, joint vs sequential"),
    "reaching": ("vsa_jax.experiments.reaching", "R1, R2: one-link MACCEPA-VD rapid reaching, variable damping"),
    "hopper": ("vsa_jax.experiments.hopper", "R9-R11: monopod hopping, joint vs individual phases, pushes"),
    "learning": ("vsa_jax.experiments.learning", "R12-R15: iLQG with learned dynamics"),
    "codesign": ("vsa_jax.experiments.codesign",
                 "MACCEPA co-design: spring and geometry optimised with the swing time (implicit gradients)"),
    "speed": ("vsa_jax.experiments.speed", "solver speed: acrobot, swing, multi-phase, batched multi-start"),
    "mpc": ("vsa_jax.experiments.mpc",
            "receding-horizon iLQR: hopper, 400 N pushes; swing, 20 % mass error (about 5 min; --quick: 30-60 s)"),
}
DEFAULT = "swing"
#: Experiments whose sweep is split over processes: ``--processes N`` local ones, or the
#: processes of a SLURM job step (``srun vsa-bench reach-range``).
SPLIT_OVER_PROCESSES = ("reach-range",)


def _one_device_per_core() -> None:
    """Expose every CPU core as a JAX device, so that ``solve_batch`` shards multi-starts over
    all cores (single solves still run on device 0). Only for this process, only if the
    user's XLA_FLAGS do not set it and JAX has not started; ``VSA_JAX_XLA_TUNING=0`` opts out."""
    from .xla_tuning import ENABLED

    flags = os.environ.get("XLA_FLAGS", "")
    if not ENABLED or "xla_force_host_platform_device_count" in flags:
        return
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()


def _enable_compilation_cache() -> None:
    """Keep compiled solver programs between runs (~/.cache/vsa_jax/jax, or
    $VSA_JAX_CACHE; set it to an empty string to disable): a second run of an experiment
    then skips most of its compile time."""
    path = os.environ.get("VSA_JAX_CACHE", str(Path.home() / ".cache" / "vsa_jax" / "jax"))
    if not path:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _seed(text: str) -> int:
    """argparse type of --seed: an integer in [0, 2**63), what numpy and JAX accept."""
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}") from None
    if not 0 <= seed < 2**63:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer below 2**63, got {text}")
    return seed


def _processes(text: str) -> int:
    """argparse type of --processes: a positive integer."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return n


def _run_in_process(module: str, out: str, quick: bool, seed: int) -> dict:
    """One of the ``--processes`` workers (already joined by ``jax.distributed``)."""
    _enable_compilation_cache()
    return importlib.import_module(module).run(Path(out), quick=quick, seed=seed)


def _run_over_processes(module: str, out: Path, args) -> None:
    """Run ``module`` in ``args.processes`` local processes and print its comparison table
    (the workers' own output is not shown; process 0 writes the files)."""
    from .distributed import launch_local
    from .experiments.common import comparison_table

    data = launch_local(args.processes, "vsa_jax.cli:_run_in_process", (module, str(out), args.quick, args.seed),
                        timeout=math.inf)[0]
    rows = [(f"{q['quantity']} ({q['unit']})" if q["unit"] else q["quantity"], q["ours"], q["thesis"])
            for q in data.get("comparison", [])]
    print(comparison_table(rows))
    print(f"{args.processes} processes, {data['settings']['wall_time_s']:.1f} s in the experiment", flush=True)


def _unwritable(out: Path) -> str | None:
    """Why results cannot be written to ``out`` (None if they can): creates it and writes,
    then removes, a probe file the way the experiments write, so that an unusable --out
    fails before the run rather than after it."""
    from .io import atomic_open

    probe = out / ".vsa-bench-write-probe"
    try:
        with atomic_open(probe, "wb") as f:
            f.write(b"ok")
        os.unlink(probe)
    except OSError as err:
        return f"cannot write results to --out {out}: {err.strerror or err}"
    return None


def main(argv=None) -> int:
    """Run ``vsa-bench``; returns the exit status: 0 done, 2 bad usage or an unwritable
    --out (one line on stderr), 130 interrupted (Ctrl-C). Files are written atomically, so
    an interruption leaves no partial result file behind."""
    parser = argparse.ArgumentParser(prog="vsa-bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiment", nargs="?", default=DEFAULT,
                        choices=sorted(EXPERIMENTS) + ["all"],
                        help=f"what to run (default: {DEFAULT}); 'all' runs every experiment")
    parser.add_argument("--quick", action="store_true", help="small settings (seconds to a minute)")
    parser.add_argument("--out", default="results", help="output directory (default: results/)")
    parser.add_argument("--seed", type=_seed, default=0, help="random seed, a non-negative integer (default: 0)")
    parser.add_argument("--list", action="store_true", help="list the experiments and exit")
    parser.add_argument("--processes", type=_processes, default=1, metavar="N",
                        help=f"split the sweep of {', '.join(SPLIT_OVER_PROCESSES)} over N local processes "
                             "(jax.distributed; under srun the job step's processes share it instead)")
    args = parser.parse_args(argv)
    names = list(EXPERIMENTS) if args.experiment == "all" else [args.experiment]
    split = len(names) == 1 and names[0] in SPLIT_OVER_PROCESSES
    if args.processes > 1 and not split:
        parser.error(f"--processes applies to {', '.join(SPLIT_OVER_PROCESSES)} only")
    if args.list:
        for name, (_, desc) in EXPERIMENTS.items():
            print(f"{name:12s} {desc}")
        return 0
    out = Path(args.out)
    try:
        problem = _unwritable(out)
        if problem:
            print(f"vsa-bench: {problem}", file=sys.stderr)
            return 2
        os.environ.setdefault("MPLBACKEND", "Agg")  # files only: no window, also without a display
        if args.processes == 1:
            _one_device_per_core()  # the workers of --processes have one device each
        _enable_compilation_cache()
        if split and args.processes == 1:
            from .distributed import initialize

            initialize()  # an srun job step: join its processes (nothing to do otherwise)
        for name in names:
            module, desc = EXPERIMENTS[name]
            print(f"== {name}: {desc}{' (quick)' if args.quick else ''}", flush=True)
            t0 = time.perf_counter()
            if args.processes > 1:
                _run_over_processes(module, out, args)
            else:
                importlib.import_module(module).run(out, quick=args.quick, seed=args.seed)
            print(f"== {name} finished in {time.perf_counter() - t0:.1f} s; results in {out}/", flush=True)
    except KeyboardInterrupt:
        print("vsa-bench: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
