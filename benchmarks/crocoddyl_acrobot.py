"""Reference run of Crocoddyl's DDP / box-DDP on the acrobot benchmark of `vsa-bench speed`.

`vsa-bench speed` compares the solver's speed with a well-known C++ DDP library on the
acrobot (vsa_jax.models.acrobot). A time alone says little unless both solvers stop at the same
cost, so this script runs that library (Crocoddyl, ``pip install crocoddyl``; not a
dependency of vsa_jax — use a separate environment) on exactly the same problem and records
how many iterations it takes and which cost it stops at. `vsa-bench speed` then also times
our solver up to the first iterate that is at least as good (``speed.CROCODDYL``).

The dynamics, their Jacobians and the terminal-cost derivatives come from vsa_jax's own
model through JAX (so both solvers see the same problem to the last bit); Crocoddyl runs
them through Python action models, so its wall time here is not its C++ speed and is
not recorded — only iterations and costs are. Initial guess: the benchmark's u = 0 with the
states of its rollout (a feasible start, like ours); Crocoddyl's default start (every
state x0, i.e. multiple-shooting gaps) is recorded too.

    python benchmarks/crocoddyl_acrobot.py [--out benchmarks/data/crocoddyl_acrobot.json]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import crocoddyl
import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from vsa_jax.ilqr import phase_step  # noqa: E402  (also switches on float64)
from vsa_jax.io import write_text  # noqa: E402
from vsa_jax.models import acrobot  # noqa: E402

OUT = pathlib.Path(__file__).parent / "data" / "crocoddyl_acrobot.json"


def _models(bounded: bool):
    prm = acrobot.default_params()
    prob = acrobot.problem(bounded)
    dt = acrobot.DT
    step_fn = phase_step(prob, prob.phases[0])
    step = jax.jit(lambda x, u: step_fn(x, u, dt, prm))
    jac = jax.jit(jax.jacfwd(lambda x, u: step_fn(x, u, dt, prm), argnums=(0, 1)))
    terminal = jax.jit(lambda x: prob.terminal_cost(x, prm))
    grad = jax.jit(jax.grad(lambda x: prob.terminal_cost(x, prm)))
    hess = jax.jit(jax.hessian(lambda x: prob.terminal_cost(x, prm)))
    weight = 1e-4 * dt  # running cost 1e-4 u^2 integrated over the step

    class Running(crocoddyl.ActionModelAbstract):
        def __init__(self):
            crocoddyl.ActionModelAbstract.__init__(self, crocoddyl.StateVector(4), 1, 1)
            if bounded:
                self.u_lb = np.array([-acrobot.TORQUE_LIMIT])
                self.u_ub = np.array([acrobot.TORQUE_LIMIT])

        def calc(self, data, x, u=None):
            if u is None:
                data.xnext[:] = x
                data.cost = 0.0
                return
            data.xnext[:] = np.asarray(step(x, u))
            data.cost = weight * float(u @ u)

        def calcDiff(self, data, x, u=None):
            if u is None:
                return
            A, B = jac(x, u)
            data.Fx[:, :] = np.asarray(A)
            data.Fu[:] = np.asarray(B)[:, 0]
            data.Lx[:] = 0.0
            data.Lxx[:, :] = 0.0
            data.Lxu[:] = 0.0
            data.Lu[:] = 2.0 * weight * u
            data.Luu[:, :] = 2.0 * weight

    class Terminal(crocoddyl.ActionModelAbstract):
        def __init__(self):
            crocoddyl.ActionModelAbstract.__init__(self, crocoddyl.StateVector(4), 1, 1)

        def calc(self, data, x, u=None):
            data.xnext[:] = x
            data.cost = float(terminal(x))

        def calcDiff(self, data, x, u=None):
            data.Lx[:] = np.asarray(grad(x))
            data.Lxx[:, :] = np.asarray(hess(x))

    return Running(), Terminal()


def run_one(bounded: bool, feasible_start: bool, max_iter: int = 1000) -> dict:
    running, terminal = _models(bounded)
    N = acrobot.NUM_STEPS
    shooting = crocoddyl.ShootingProblem(np.asarray(acrobot.X0), [running] * N, terminal)
    solver = crocoddyl.SolverBoxDDP(shooting) if bounded else crocoddyl.SolverDDP(shooting)
    costs = []

    class Record(crocoddyl.CallbackAbstract):
        def __init__(self):
            crocoddyl.CallbackAbstract.__init__(self)

        def __call__(self, s):
            costs.append(float(s.cost))

    solver.setCallbacks([Record()])
    us = [np.zeros(1)] * N
    xs = shooting.rollout(us) if feasible_start else []
    converged = solver.solve(xs, us if feasible_start else [], max_iter, False)
    u = np.array(solver.us)[:, 0]
    return {"solver": type(solver).__name__, "bounded": bounded, "feasible_start": feasible_start,
            "converged": bool(converged), "iterations": int(solver.iter), "cost": float(solver.cost),
            "stop": float(solver.stop), "fraction_on_bounds": float(np.mean(np.abs(u) >= 0.999 * acrobot.TORQUE_LIMIT)),
            "cost_history": costs}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    runs = [run_one(b, f) for b in (False, True) for f in (True, False)]
    for r in runs:
        print(f"{r['solver']:13s} bounded={r['bounded']!s:5s} feasible_start={r['feasible_start']!s:5s} "
              f"converged={r['converged']!s:5s} iterations={r['iterations']:4d} cost={r['cost']:.6g}")
    data = {"crocoddyl": crocoddyl.__version__, "jax": jax.__version__, "runs": runs}
    write_text(args.out, json.dumps(data, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
