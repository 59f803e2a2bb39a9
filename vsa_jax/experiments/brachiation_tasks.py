"""Moved to :mod:`vsa_jax.tasks.brachiation` (this name is kept while imports move)."""

from ..tasks.brachiation import *  # noqa: F403
from ..tasks.brachiation import _effective_u, _time_cost  # noqa: F401
