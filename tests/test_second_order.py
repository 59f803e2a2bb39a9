"""Second derivatives through solve: forward over reverse (jax.hessian) against central
finite differences of the first-order implicit gradient, and a named error for reverse
over reverse."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import HybridProblem, ILQROptions, Phase, Status, solve, solve_batch

N = 30
U_MAX = 4.0
TIGHT = ILQROptions(max_iter=2000, tol=1e-11)
X0, T = jnp.array([0.1, 0.0]), 3.0


def _pendulum():
    def f(x, u, p):
        return jnp.array([x[1], -9.81 * jnp.sin(x[0]) - 0.1 * x[1] + u[0] / p["mass"]])

    phase = Phase(f, N, lambda x, u, p: 1e-2 * u @ u, -U_MAX, U_MAX)
    phi = lambda x, p: 100 * ((x[0] - p["target"]) ** 2 + 0.1 * x[1] ** 2)  # noqa: E731
    return HybridProblem((phase,), phi, 2, 1)


PROBLEM = _pendulum()


def _solve(theta, options=TIGHT):
    return solve(PROBLEM, X0, jnp.zeros((N, 1)), {"target": theta[0], "mass": theta[1]}, T, options=options)


def loss_and_solution(theta):
    s = _solve(theta)
    return jnp.sum((s.x[-1] - jnp.array([3.0, 0.1])) ** 2) + jnp.sum(s.u**2), (s.status, s.u)


def loss(theta):
    return loss_and_solution(theta)[0]


THETA = jnp.array([np.pi, 1.0])


def test_hessian_is_the_derivative_of_the_implicit_gradient():
    def gradient(theta):
        grad, solution = jax.grad(loss_and_solution, has_aux=True)(theta)
        return grad, (grad, *solution)

    # jax.hessian(f) is jacfwd(jacrev(f)), for a scalar f jacfwd(grad(f)): here with the
    # gradient and the solution as by-products, so that one program gives everything.
    derivatives = jax.jit(jax.jacfwd(gradient, has_aux=True))
    hessian, (_, status, u) = derivatives(THETA)
    assert int(status) == Status.CONVERGED
    assert np.sum(np.abs(np.asarray(u)) >= U_MAX) >= 3  # bounds are active
    h = 1e-5
    grad = lambda theta: np.asarray(derivatives(theta)[1][0])  # noqa: E731  the implicit gradient
    fd = np.stack([(grad(THETA.at[i].add(h)) - grad(THETA.at[i].add(-h))) / (2 * h) for i in range(2)], axis=1)
    hessian = np.asarray(hessian)
    assert np.all(np.isfinite(hessian))
    np.testing.assert_allclose(hessian, fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(fd)))
    np.testing.assert_allclose(hessian, hessian.T, rtol=1e-8)


def test_jax_hessian_itself_traces():  # forward over reverse, as above
    assert jax.eval_shape(jax.hessian(loss), THETA).shape == (2, 2)


def _grad_of_grad(f):
    return jax.grad(lambda t: jax.grad(f)(t)[0])


@pytest.mark.parametrize("second", [_grad_of_grad, lambda f: jax.jacrev(jax.grad(f))], ids=["grad_grad", "jacrev_grad"])
def test_reverse_over_reverse_raises_a_named_error(second):
    with pytest.raises(NotImplementedError, match=r"^solve has no second-order reverse-mode derivative .*"
                                                  r"jax\.hessian\(f\) or jax\.jacfwd\(jax\.grad\(f\)\)"):
        jax.eval_shape(second(loss), THETA)  # traced only: the error is raised while transposing


def test_reverse_over_reverse_of_a_batch_raises_the_same_error():
    def batch_loss(theta):
        # Members one after another (a lax.map): inside it the solution's derivative is
        # partially evaluated before the outer derivative transposes it.
        res = solve_batch(PROBLEM, X0, jnp.zeros((2, N, 1)), {"target": theta[0], "mass": theta[1]}, T,
                          strategy="map")
        return jnp.sum(res.solutions.u**2)

    with pytest.raises(NotImplementedError, match="^solve has no second-order reverse-mode derivative"):
        jax.eval_shape(_grad_of_grad(batch_loss), THETA)
