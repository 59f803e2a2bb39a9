"""`vsa-bench`: reproduce the thesis' results and time the solver.

    vsa-bench [EXPERIMENT | all] [--quick] [--out DIR] [--seed N] [--processes N]

Each experiment prints our numbers next to the thesis', writes DIR/EXPERIMENT.json,
DIR/EXPERIMENT_solutions.npz (the solutions behind the numbers, each replayable) and PNG
figures. Without an experiment name the single brachiation swing (R3, R4, R6) runs.
Run times are for two CPU cores, the first run (later runs reuse compiled programs from
~/.cache/vsa_jax, or $VSA_JAX_CACHE; set it empty to disable).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import math
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple, NoReturn


class Entry(NamedTuple):
    module: str  # has run(out_dir, quick=False, seed=0) -> dict
    description: str
    run_time: str  # full run, then --quick, on two CPU cores
    extra: str | None = None  # the optional extra it needs (a key of EXTRAS)


#: Optional extras: the module whose presence says the extra is installed.
EXTRAS = {"mjx": "mujoco.mjx"}


def _missing_extra(entry: Entry) -> str | None:
    """The extra ``entry`` needs if it is not installed (looked up without importing it)."""
    if entry.extra is None:
        return None
    try:
        found = importlib.util.find_spec(EXTRAS[entry.extra]) is not None
    except ModuleNotFoundError:  # its parent package is missing
        found = False
    return None if found else entry.extra


def _install_command(extra: str) -> str:
    """The command that installs the optional extra ``extra``."""
    return f"python -m pip install 'vsa_jax[{extra}]'"


EXPERIMENTS = {
    "swing": Entry("vsa_jax.experiments.swing", "R3, R4, R6: single brachiation swing, temporal optimisation",
                   "1 min; --quick 25 s"),
    "reach-range": Entry("vsa_jax.experiments.reach_range",
                         "R5: reachable bar distances, variable vs constant stiffness", "1.5 min; --quick 25 s"),
    "multiphase": Entry("vsa_jax.experiments.multiphase", "R7, R8: swing-up and two swings, joint vs sequential",
                        "2 min; --quick 30 s"),
    "reaching": Entry("vsa_jax.experiments.reaching", "R1, R2: one-link MACCEPA-VD rapid reaching, variable damping",
                      "2-4 min; --quick 20 s"),
    "hopper": Entry("vsa_jax.experiments.hopper", "R9-R11: monopod hopping, joint vs individual phases, pushes",
                    "3 min; --quick 30 s"),
    "learning": Entry("vsa_jax.experiments.learning", "R12-R15: iLQG with learned dynamics", "40 min; --quick 30 s"),
    "codesign": Entry("vsa_jax.experiments.codesign",
                      "MACCEPA co-design: spring and geometry optimised with the swing time (implicit gradients)",
                      "1 min; --quick 15 s"),
    "constraints": Entry("vsa_jax.experiments.constraints",
                         "bar grasp as an equality vs a penalty, motor limits, gradients through constraints",
                         "5 min; --quick 2 min"),
    "speed": Entry("vsa_jax.experiments.speed", "solver speed: acrobot, swing, multi-phase, batched multi-start",
                   "10 min; --quick 1 min"),
    "mpc": Entry("vsa_jax.experiments.mpc",
                 "receding-horizon iLQR: hopper under 400 N pushes, swing with a 20 % link-1 mass error",
                 "11 min; --quick 30 s"),
    "mjcf": Entry("vsa_jax.experiments.mjcf",
                  "MJCF arm through MuJoCo MJX vs the same arm by hand (needs vsa_jax[mjx])",
                  "3.5 min; --quick 1 min", extra="mjx"),
    "mjcf-contact": Entry("vsa_jax.experiments.mjcf_contact",
                          "MJCF leg in MuJoCo's soft contact: push-off, jump in one phase vs stance + flight "
                          "(needs vsa_jax[mjx])", "5.5 min; --quick 5 min, nearly all compiling", extra="mjx"),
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


class ProcessesFailed(RuntimeError):
    """A ``--processes`` worker failed (its process, how, and the end of its output)."""


def _run_over_processes(module: str, out: Path, args) -> None:
    """Run ``module`` in ``args.processes`` local processes and print its comparison table
    (the workers' own output is not shown; process 0 writes the files)."""
    from .distributed import ProcessGroupError, launch_local
    from .experiments.framework import print_comparison

    try:
        data = launch_local(args.processes, "vsa_jax.cli:_run_in_process", (module, str(out), args.quick, args.seed),
                            timeout=math.inf)[0]
    except ProcessGroupError as err:
        raise ProcessesFailed(str(err)) from None
    print_comparison(data.get("comparison", []))
    print(f"{args.processes} processes, {data['settings']['wall_time_s']:.1f} s in the experiment", flush=True)


def _unwritable(out: Path) -> str | None:
    """Why results cannot be written to ``out`` (None if they can): the experiments' own
    check (:func:`vsa_jax.experiments.common.check_writable`: create it, write and remove a
    probe file the way results are written), so that an unusable --out fails before the
    run rather than after it."""
    from .experiments.common import check_writable

    try:
        check_writable(out)
    except OSError as err:
        return f"cannot write results to --out {out}: {err.strerror or err}"
    return None


def _exit_at_once(status: int) -> NoReturn:
    """End the process with ``status`` now: flush stdout and stderr, then ``os._exit``,
    skipping the interpreter's shutdown. After Ctrl-C, native XLA threads may still be at
    work for the interrupted run (JAX runs programs asynchronously, and compiles); a normal
    shutdown tears the runtime down beneath them, which can end in a segmentation fault
    after "interrupted" instead of exit 130. Nothing is lost: every result file is complete
    (written atomically) and an interrupted run's partial result set is already removed."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(status)


def main(argv=None) -> int:
    """Run ``vsa-bench``; returns the exit status: 0 done, 1 a ``--processes`` worker failed
    (which one and how, on stderr), 2 bad usage or an unwritable --out (one line on
    stderr), 130 interrupted (Ctrl-C). Files are written atomically and a
    run's files as one set, so an interruption leaves no partial result file behind.

    argv: the arguments; None (the ``vsa-bench`` command itself) reads ``sys.argv``, and
    then an interruption ends the process at once with status 130 (:func:`_exit_at_once`)
    instead of returning it.
    """
    listing = [f"{name:12s} {e.description} ({e.run_time})" for name, e in EXPERIMENTS.items()]
    epilog = "experiments (run time):\n" + "\n".join(f"  {line}" for line in listing)
    parser = argparse.ArgumentParser(prog="vsa-bench", description=__doc__, epilog=epilog,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiment", nargs="?", default=DEFAULT,
                        choices=sorted(EXPERIMENTS) + ["all"],
                        help=f"what to run (default: {DEFAULT}); 'all' runs every experiment")
    parser.add_argument("--quick", action="store_true",
                        help="small settings: a check that everything runs, not the thesis' numbers (about 30 s each)")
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
        print("\n".join(listing))
        return 0
    missing = {n: extra for n in names if (extra := _missing_extra(EXPERIMENTS[n]))}
    if missing and len(names) == 1:
        extra = missing[names[0]]
        print(f"vsa-bench: {names[0]} needs the {extra} extra: {_install_command(extra)}", file=sys.stderr)
        return 2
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
            module, desc = EXPERIMENTS[name].module, EXPERIMENTS[name].description
            if name in missing:
                print(f"== {name} skipped: it needs the {missing[name]} extra ({_install_command(missing[name])})",
                      flush=True)
                continue
            print(f"== {name}: {desc}{' (quick)' if args.quick else ''}", flush=True)
            t0 = time.perf_counter()
            if args.processes > 1:
                _run_over_processes(module, out, args)
            else:
                importlib.import_module(module).run(out, quick=args.quick, seed=args.seed)
            print(f"== {name} finished in {time.perf_counter() - t0:.1f} s; results in {out}/", flush=True)
    except ProcessesFailed as err:
        print(f"vsa-bench: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("vsa-bench: interrupted", file=sys.stderr)
        if argv is None:
            _exit_at_once(130)
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
