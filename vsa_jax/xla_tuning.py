"""XLA:CPU settings for the solver's loops of small operations: the package's one global
setting besides float64.

Every step of the solver's scans is a few dozen tiny operations. XLA:CPU runs each of
them as a separate kernel call (~0.1-0.3 us of dispatch each), which, not the arithmetic,
is what a step costs. A while loop whose body touches fewer bytes per iteration than the
``xla_cpu_small_while_loop_byte_threshold`` backend option (1 kB by default) is instead
compiled into one kernel: the solver then runs several times faster on CPU. That option
can only be set through ``XLA_FLAGS`` before JAX starts its backend, so importing vsa_jax
raises it to :data:`SMALL_LOOP_BYTES` if nothing has started the backend yet and the user
has not set it. When a JAX computation ran before ``import vsa_jax`` it is too late: a
warning says so once, with the fix. Accelerator backends ignore the option.

YNNPACK fusions are library calls that cannot be part of such a loop kernel, so the
solver's own programs are compiled without them (:data:`COMPILER_OPTIONS`, per program:
nothing else in the process is affected; JAX accepts compiler options on top-level jits
only, so a solve inside a user's ``jit``/``grad`` uses the defaults).

``VSA_JAX_XLA_TUNING=0`` in the environment leaves XLA alone (no flag, no options, no
warning). :func:`status` reports what is in effect; ``vsa-bench speed`` records it.
"""

from __future__ import annotations

import os
import warnings

import jax

SMALL_LOOP_BYTES = 1 << 20
_OPTION = "xla_cpu_small_while_loop_byte_threshold"
ENABLED = os.environ.get("VSA_JAX_XLA_TUNING", "1") != "0"
FIX = (f"import vsa_jax before any JAX computation runs, or start Python with "
       f"XLA_FLAGS='--xla_backend_extra_options={_OPTION}={SMALL_LOOP_BYTES}' "
       f"(VSA_JAX_XLA_TUNING=0 silences this)")


def _backend_started() -> bool:
    """Whether a JAX backend has started, so that XLA has read its flags already.

    JAX refuses to change the number of CPU devices once a backend exists; trying it (and
    setting the value back) tells, with public API only. False where the option does not
    exist (older JAX): the flag is then set, as on a fresh process."""
    try:
        current = jax.config.jax_num_cpu_devices
    except AttributeError:  # pragma: no cover - older jax
        return False
    try:
        jax.config.update("jax_num_cpu_devices", 2 if current == 1 else 1)
    except RuntimeError:
        return True
    jax.config.update("jax_num_cpu_devices", current)
    return False


def _request_loop_kernels() -> tuple[bool, str]:
    """Add the small-loop threshold to XLA_FLAGS. Returns (in effect, why)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if _OPTION in flags:
        return True, "set in XLA_FLAGS"
    if _backend_started():
        return False, "the JAX backend had started before vsa_jax was imported"
    entry = f"{_OPTION}={SMALL_LOOP_BYTES}"
    tokens = flags.split()
    for i, tok in enumerate(tokens):
        if tok.startswith("--xla_backend_extra_options="):
            tokens[i] = f"{tok},{entry}"
            break
    else:
        tokens.append(f"--xla_backend_extra_options={entry}")
    os.environ["XLA_FLAGS"] = " ".join(tokens)
    return True, "set by vsa_jax at import"


if ENABLED:
    LOOP_KERNELS, _REASON = _request_loop_kernels()
else:
    LOOP_KERNELS, _REASON = False, "VSA_JAX_XLA_TUNING=0"

# The YNNPACK option exists in the XLA of jaxlib >= 0.10 (an unknown option is a compile
# error); jit accepts compiler_options from jax 0.4.36 on.
COMPILER_OPTIONS = ({"xla_cpu_experimental_ynn_fusion_type": ""}
                    if ENABLED and jax.__version_info__ >= (0, 10, 0) else None)


def jit_kwargs() -> dict:
    """Keyword arguments for a top-level ``jax.jit`` of one of the solver's programs."""
    return {} if COMPILER_OPTIONS is None else {"compiler_options": COMPILER_OPTIONS}


def status() -> dict:
    """What is in effect: ``{"enabled", "loop_kernels", "reason", "compiler_options"}``.

    ``loop_kernels`` is True when the small-loop threshold reached XLA (it matters on CPU
    only); ``reason`` says why or why not.
    """
    return {"enabled": ENABLED, "loop_kernels": LOOP_KERNELS, "reason": _REASON,
            "compiler_options": dict(COMPILER_OPTIONS or {})}


def _warn_if_ineffective() -> None:
    if ENABLED and not LOOP_KERNELS:
        try:
            on_cpu = jax.default_backend() == "cpu"
        except RuntimeError:  # pragma: no cover - no backend at all
            on_cpu = False
        if on_cpu:
            warnings.warn(
                "vsa_jax could not enable XLA:CPU loop kernels because " + _REASON
                + "; iLQR solves run several times slower. Fix: " + FIX + ".",
                RuntimeWarning, stacklevel=3)


_warn_if_ineffective()
