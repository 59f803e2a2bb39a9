import os

# Avoid the XLA CPU scheduler deadlock seen on 2-core machines with LAPACK calls inside
# vmapped scans (DESIGN.md, performance notes).
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
