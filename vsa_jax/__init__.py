"""vsa_jax: hybrid iLQR for robots with variable impedance actuators, on JAX.

Importing the package enables float64 (SPEC: float64 everywhere).
"""

import jax

jax.config.update("jax_enable_x64", True)

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("vsa_jax")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"
