"""Importing the package, its models, tasks and experiments has no hidden cost: no JAX
backend starts (that happens at the first computation), and the settings it makes are
the two the README's first screen names."""

import subprocess
import sys

MODULES = ["vsa_jax", "vsa_jax.models.brachiation", "vsa_jax.models.acrobot", "vsa_jax.models.one_link",
           "vsa_jax.models.hopper", "vsa_jax.tasks.brachiation", "vsa_jax.tasks.hopper", "vsa_jax.tasks.one_link",
           "vsa_jax.mpc", "vsa_jax.experiments.framework", "vsa_jax.experiments.swing",
           "vsa_jax.experiments.multiphase", "vsa_jax.experiments.reach_range", "vsa_jax.experiments.reaching",
           "vsa_jax.experiments.hopper", "vsa_jax.experiments.codesign", "vsa_jax.experiments.mpc"]

CHECK = """
import importlib, sys
for name in sys.argv[1:]:
    importlib.import_module(name)
import jax
from jax._src import xla_bridge
assert not xla_bridge._backends, f"a backend started: {list(xla_bridge._backends)}"
assert jax.config.jax_enable_x64
print("ok")
"""


def test_imports_start_no_backend():
    out = subprocess.run([sys.executable, "-c", CHECK, *MODULES], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == "ok"


LAYERS = """
import importlib, sys
for name in sys.argv[1:]:
    importlib.import_module(name)
above = sorted(m for m in sys.modules if m.startswith(("vsa_jax.experiments", "vsa_jax.plotting", "vsa_jax.cli")))
print(" ".join(above) or "none")
"""


def test_the_library_does_not_import_the_layers_above_it():
    """The solver, models, tasks and learner import neither the experiments, the plotting
    nor the CLI: those build on the library, not the other way round."""
    library = ["vsa_jax", "vsa_jax.tasks.brachiation", "vsa_jax.tasks.hopper", "vsa_jax.tasks.one_link",
               "vsa_jax.learning.ilqg_ld", "vsa_jax.learning.local_regression", "vsa_jax.mpc"]
    out = subprocess.run([sys.executable, "-c", LAYERS, *library], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == "none"
