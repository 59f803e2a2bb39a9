"""Implicit gradients of a converged solve: :mod:`vsa_jax.ilqr.adjoint`, re-exported."""

from .ilqr.adjoint import (
    GradientCheck,
    active_bounds,
    costates,
    gradient_check,
    lagrangian_hessians,
    solution_vjp,
    warn_if_undefined,
)

__all__ = ["GradientCheck", "active_bounds", "costates", "gradient_check", "lagrangian_hessians", "solution_vjp",
           "warn_if_undefined"]
