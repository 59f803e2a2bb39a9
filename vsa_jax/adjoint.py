"""Implicit gradients of a converged solve: :mod:`vsa_jax.ilqr.adjoint`, re-exported."""

from .ilqr.adjoint import active_bounds, costates, lagrangian_hessians, solution_vjp

__all__ = ["active_bounds", "costates", "lagrangian_hessians", "solution_vjp"]
