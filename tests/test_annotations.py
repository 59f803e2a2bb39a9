"""The public API is fully annotated: every parameter and every return of the functions
``vsa_jax`` exports and of the public module-level functions of its core modules, its
models, tasks, learner (``vsa_jax.learning``) and experiment framework, and the annotations
(strings, under ``from __future__ import annotations``) name real types."""

import importlib
import inspect
import pkgutil
import typing

import pytest

import vsa_jax

MODULES = [
    "vsa_jax.ilqr", "vsa_jax.problem", "vsa_jax.timing", "vsa_jax.multistart", "vsa_jax.mpc",
    "vsa_jax.adjoint", "vsa_jax.envelope", "vsa_jax.joining", "vsa_jax.io", "vsa_jax.integrators",
    "vsa_jax.orbit", "vsa_jax.boxqp", "vsa_jax.smallmat", "vsa_jax.actuators", "vsa_jax.distributed",
    "vsa_jax.xla_tuning", "vsa_jax.checks", "vsa_jax.compilation", "vsa_jax.outer",
    "vsa_jax.tasks.brachiation", "vsa_jax.tasks.hopper", "vsa_jax.tasks.one_link", "vsa_jax.models.brachiation",
    "vsa_jax.models.hopper", "vsa_jax.models.one_link", "vsa_jax.models.acrobot", "vsa_jax.learning.local_regression",
    "vsa_jax.learning.ilqg_ld", "vsa_jax.learning.learner_state", "vsa_jax.tasks.brachiation_learning",
    "vsa_jax.experiments.framework", "vsa_jax.experiments.common",
] + [f"vsa_jax.{package}.{m.name}" for package in ("ilqr", "mpc")
     for m in pkgutil.iter_modules(importlib.import_module(f"vsa_jax.{package}").__path__)]


def _function(obj):
    """The plain function behind ``obj`` (through ``jax.jit``, ``functools.cache``,
    ``contextlib.contextmanager`` and other wrappers that set ``__wrapped__``), or None
    for anything that is not a function (classes, modules, constants)."""
    if inspect.isclass(obj) or inspect.ismodule(obj):
        return None
    try:
        fn = inspect.unwrap(obj)
    except ValueError:  # a cycle of __wrapped__
        return None
    return fn if inspect.isfunction(fn) else None


def _public_functions():
    found = {}
    for name in vsa_jax.__all__:
        fn = _function(getattr(vsa_jax, name))
        if fn is not None:
            found[f"{fn.__module__}.{fn.__qualname__}"] = fn
    for module_name in MODULES:
        module = importlib.import_module(module_name)
        for name, obj in vars(module).items():
            if name.startswith("_"):
                continue
            fn = _function(obj)
            if fn is not None and fn.__module__ == module.__name__:
                found[f"{module_name}.{name}"] = fn
    return dict(sorted(found.items()))


def _missing_annotations(fn) -> list[str]:
    """Parameters (except self/cls) without an annotation, and "return" if the return
    has none."""
    sig = inspect.signature(fn)
    missing = [p for p, v in sig.parameters.items()
               if v.annotation is inspect.Parameter.empty and p not in ("self", "cls")]
    if sig.return_annotation is inspect.Signature.empty:
        missing.append("return")
    return missing


FUNCTIONS = _public_functions()


def test_functions_are_found():
    # Plain, jitted and cached functions and the exported ones are all collected.
    for name in ("vsa_jax.ilqr.program.solve", "vsa_jax.ilqr.rollout.rollout", "vsa_jax.ilqr.linearize.linearize",
                 "vsa_jax.io.atomic_open", "vsa_jax.mpc.closed_loop.time_based_plant", "vsa_jax.joining.join_solutions",
                 "vsa_jax.problem.time_grid",
                 "vsa_jax.actuators.maccepa_torque", "vsa_jax.distributed.launch_local"):
        assert name in FUNCTIONS, name
    assert len(FUNCTIONS) > 60


def test_checker_reports_what_is_missing():
    def partly(a: int, b, *args, c=1, **kw) -> None:
        pass

    def no_return(self, x: float):
        pass

    assert _missing_annotations(partly) == ["b", "args", "c", "kw"]
    assert _missing_annotations(no_return) == ["return"]


@pytest.mark.parametrize("name", list(FUNCTIONS))
def test_fully_annotated(name):
    fn = FUNCTIONS[name]
    missing = _missing_annotations(fn)
    assert not missing, f"{name}: no annotation for {', '.join(missing)}"
    try:
        typing.get_type_hints(fn)
    except Exception as err:  # noqa: BLE001 - reported with the function named
        pytest.fail(f"{name}: the annotations do not resolve to types: {type(err).__name__}: {err}")
