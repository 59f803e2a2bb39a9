"""Co-design of the brachiator's MACCEPA: spring and geometry optimised with the swing.

The single swing d_L = 0.42 m -> d_R = 0.46 m of ``swing.py`` (cost (4.42): control
effort, R2 F^2 spring-tension effort, terminal gripper error) is optimal-controlled for a
*given* robot. Here the robot's elbow actuator is optimised as well: what design of the
MACCEPA makes the optimally controlled swing cheapest?

What is optimised
-----------------
The design vector d holds the fields of :class:`vsa_jax.actuators.MaccepaParams` a
builder can change (``DESIGN_NAMES``):

- ``kappa_s``: spring constant (N/m), thesis 771 N/m;
- ``B``: lever length (m), thesis 0.03 m;
- ``C``: pin displacement, the distance of the spring anchor from the joint (m),
  thesis 0.125 m;
- ``r_d``: radius of the pre-tension drum (m), thesis 0.01 m.

The spring's rest length is not a separate field: it is l0 = C - B (the spring exactly
spans the lever-pin distance at alpha = 0 without pre-tension), so it changes with B and
C. Each variable is bounded to [0.5, 2] times the thesis' value (``BOUND_FACTORS``): a
factor of two either way is what a different off-the-shelf spring, lever or drum gives
without redesigning the arm (link masses, lengths and the servos stay as in Table 4.1,
so the design must stay near the built one for the model to remain valid), and the
bounds keep every design physical: all positive and C >= 0.0625 m > 0.06 m >= B, the
MACCEPA's non-singularity condition C > B. The swing time T is optimised jointly,
within ``tasks.brachiation.T_BOUNDS``.

Method: implicit gradients of the optimal cost
----------------------------------------------
For a design d and a swing time T, J*(d, T) = min_u J(u; d, T) is the optimal cost that
iLQR converges to. Its gradient with respect to (d, T) comes from ``jax.grad`` through
:func:`vsa_jax.solve`, whose reverse-mode derivative is the implicit (adjoint) one at the
converged solution (:mod:`vsa_jax.adjoint`): for the cost itself this is the envelope
theorem, dJ*/dtheta = dJ/dtheta at fixed optimal controls u* (the controls' own
sensitivity drops out because grad_u J = 0 on the free controls and bound ones stay on
their bounds), taken through one rollout. One gradient therefore costs about one solver
iteration on top of the solve. Both derivatives -- with respect to the four MACCEPA
parameters and to the duration T -- come out of the same call; the whole experiment runs
on this one compiled program (solve + gradient), so the optimal costs of the reach range
and the finite differences use it too.

The variables are optimised in a normalised log parametrisation z_i = log(d_i / d_i^thesis)
(bounds log 0.5 <= z_i <= log 2, equal scale for all four) and log T, with optax's Adam
(cosine-decayed step sizes; the swing time gets a smaller step because J* is much more
curved in log T than in z) and projection onto the bounds after each step. Safeguards:
a step is accepted only if its solve converged (the implicit gradient is NaN otherwise)
and the optimal cost did not increase; otherwise the step is halved (``backtracks``
times) and the optimisation stops if no halving is accepted. Every solve is warm started
from the controls of the last accepted solution. Both searches, this one and the 1-D
secant in log T below, are the library's one outer loop (:func:`vsa_jax.outer.minimise`,
``OPTAX`` and ``SECANT``), and every "best of several starts" follows
:mod:`vsa_jax.ilqr.selection` (converged first, then the lowest cost).

Schedule: (1) the thesis' design is solved from the swing's standard initial guesses
(zeros, a u1 ramp) at T = 0.8 s, its swing time is optimised alone (1-D safeguarded
secant on dJ*/dlog T), and it is solved again from the same guesses at that T: the
"initial" point, the thesis' design at its best T; (2) joint Adam on (z, log T) from
there; (3) T alone is polished at the final design; (4) the final design is re-solved
from scratch (the same initial guesses as the initial design, at its optimal T; the
better one is kept), so that the reported final cost does not depend on the
warm-started path: ``final.cost`` is the path's cost, ``final.cost_resolved`` the
reported one.

Solver tolerance: every solve runs to stationarity ``ILQROptions(tol=1e-6)`` (the
projected gradient of J, relative to J, per unit of command). The envelope gradient is
the derivative of J* only at a stationary point, and a solve that is not converged gives
no gradient at all (NaN): such points are not used. The gradient check is made at a
fresh solve.

Reach range
-----------
Both designs then swing to every target bar d_R in 0.38-0.58 m (reached within the 1 cm
of R5, ``reach_range``, whose reach interval is reused). Each target is
solved at its own optimal swing time: the 1-D secant on dJ*/dlog T above (not the
policy-Newton temporal optimisation of ``timing``, so everything stays on the one
compiled program), starting from the neighbouring target's solution and T and from the
standard guesses, keeping the best. The design is the one optimised for 0.46 m only; the
range says whether it is better across other bar distances as well.

Gradient check
--------------
At the initial point (a fresh solve), the implicit derivative dJ*/dB (and that of every
other design variable, ``gradient_check_all``; physical units) against a central finite
difference of J* at B (1 +- h), h = 1e-4, each side re-solved to the same tolerance from
the initial solution.

Assumptions
-----------
- The model of ``models.brachiation`` (links, servos, friction) stays the thesis' one;
  only the MACCEPA changes. The start state depends on the links only, so it is the same
  for every design; the pre-tension command range (0 <= u2 <= pi/2) stays fixed, which is
  why ``r_d`` (pre-tension per radian) is a design variable.
- The cost weights stay those of the swing (4.42), so "better" means a lower value of
  the thesis' measure -- tension effort R2 int F^2 dt plus the terminal gripper error
  (the command term is negligible; ``cost_terms`` splits J*) -- not of, e.g., energy.
- J* is a local optimum (iLQR), and the design optimum found is local as well.
- Quick mode: N = 100 Euler steps, few design iterations; full mode: N = 400 as in R3.

Saved solutions: the thesis' design ("initial") and the co-designed one ("final", the
re-solved swing), and every swing of the range (``range_initial_d0.46``, ...), each with
the robot, target and T it was solved with.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..ilqr import ILQROptions
from ..ilqr.selection import best_index
from ..models import brachiation as br
from ..outer import Evaluation, OuterMethod, OuterOptions, minimise
from ..plotting import codesign as plots
from ..tasks import brachiation as bt
from ..tasks.brachiation import T_BOUNDS, swing_starts
from . import framework
from .common import comparison_table
from .design_gradient import (
    BOUND_FACTORS,
    DESIGN_NAMES,
    DESIGN_UNITS,
    Evaluator,
    Point,
    cost_and_gradient,
    design_from_z,  # noqa: F401 - part of this module's interface
    design_path,
    evaluation,
    gradient_check,
    robot_with,
    thesis_design,
)
from .framework import Quantity, SavedSolution

NAME = "codesign"
CHECK_VARIABLE = "B"
#: The thesis' MACCEPA (Table 4.1) and the optimal single swing it gives (4.4.1, R3).
THESIS = {"design": {"kappa_s": 771.0, "B": 0.03, "C": 0.125, "r_d": 0.01},
          "swing": {"T": 0.806, "cost": 2.979}}
TASK = "vsa_jax.tasks.brachiation:swing_task"


def best_start(ev: Evaluator, z, log_T, guesses) -> Point:
    """Solve from every initial control sequence and keep the best point by the library's
    best-start rule (:func:`vsa_jax.ilqr.selection.best_index`: converged first, then the
    lowest finite cost; the first point if none is usable)."""
    points = [ev(z, log_T, u) for u in guesses]
    i = int(best_index(np.array([p.cost for p in points]), np.array([p.status for p in points], np.int32)))
    return points[max(i, 0)]


def minimise_T(ev: Evaluator, p: Point, max_evals: int, max_step: float = 0.1,
               curvature: float = 1e3, tol: float = 1e-4) -> Point:
    """Minimise J*(z, T) over log T alone: :func:`vsa_jax.outer.minimise` (``SECANT``), a
    safeguarded secant on dJ*/dlog T in the bracket ``T_BOUNDS``.

    The first step uses ``curvature`` as a guess of d2J*/dlog T^2; later ones the secant
    of the two latest gradients, kept inside a sign-change bracket once there is one and
    clipped to ``max_step``. Only converged points are used; a step whose solve failed is
    halved. At most ``max_evals`` steps. Returns the last accepted point (``p`` if none
    is better)."""
    if not p.ok:
        return p

    def J(log_T: float, warm: Evaluation) -> Evaluation:
        return evaluation(ev(p.z, log_T, warm.solution.u), T_only=True)

    options = OuterOptions(method=OuterMethod.SECANT, max_iter=max_evals, tol=tol, max_step=max_step,
                           curvature=curvature)
    res = minimise(J, p.log_T, options, lower=np.log(T_BOUNDS[0]), upper=np.log(T_BOUNDS[1]),
                   start=evaluation(p, T_only=True))
    return res.evaluation.data


def cost_terms(p: Point) -> dict:
    """J* split into the tension effort R2 int F^2 dt, the command effort int u' R1 u dt
    and the rest, the terminal gripper error (4.42)."""
    u = np.asarray(p.solution.u)
    dt = p.T / u.shape[0]
    tension = float(bt.R2 * np.sum(np.asarray(p.profiles["tension"])[:-1] ** 2) * dt)
    control = float(np.sum((u @ np.asarray(bt.R1)) * u) * dt)
    return {"tension": tension, "control": control, "terminal": p.cost - tension - control}


def _row(iteration: int, p: Point, stage: str, backtracks: int = 0) -> dict:
    return {"iteration": iteration, "design": p.design.tolist(), "cost": p.cost, "T": p.T,
            "grad_z": p.g_z.tolist(), "grad_log_T": p.g_log_T, "status": p.status,
            "solver_iterations": int(p.solution.iterations), "backtracks": backtracks,
            "stage": stage}


def _split_adam(lr_design: float, lr_T: float, iterations: int):
    """optax's Adam on theta = (z, log T), with a cosine-decayed step size per group (the
    swing time a smaller one: J* is much more curved in log T than in z)."""
    sched = lambda lr: optax.cosine_decay_schedule(lr, max(iterations, 1), alpha=0.1)  # noqa: E731
    design, duration, k = optax.adam(sched(lr_design)), optax.adam(sched(lr_T)), len(DESIGN_NAMES)

    def init(theta):
        return design.init(theta[:k]), duration.init(theta[k])

    @jax.jit
    def update(grads, state, params=None):
        u_design, s_design = design.update(grads[:k], state[0])
        u_T, s_T = duration.update(grads[k], state[1])
        return jnp.append(u_design, u_T), (s_design, s_T)

    return optax.GradientTransformation(init, update)


_PATH_STOPS = {"settled": "projected step below 1e-7", "max_iter": "iteration limit",
               "non_finite_derivatives": "non-finite gradient", "non_finite_step": "non-finite step"}


def codesign_path(ev: Evaluator, start: Point, s: CodesignSettings, progress):
    """Joint projected Adam on theta = (z, log T) from ``start`` (see the module
    docstring): :func:`~vsa_jax.experiments.design_gradient.design_path` in the box of
    the design and swing-time bounds, a step accepted by the outer loop's rule
    (converged, cost not higher) or halved ``s.backtracks`` times.

    Returns (last accepted point, history rows, why it stopped)."""
    res = design_path(ev, start, _split_adam(s.lr_design, s.lr_T, s.design_iterations), s.design_iterations,
                      s.backtracks, progress)
    history, iterates = [_row(0, start, "initial")], res.history["iterates"]
    for i, tried in enumerate(res.history["candidates"], start=1):
        if tried and tried[-1]["accepted"]:
            point = iterates[i].data if i < len(iterates) else res.evaluation.data
            history.append(_row(i, point, "adam", len(tried) - 1))
    reason = _PATH_STOPS.get(res.reason, f"no acceptable step after {s.backtracks} halvings")
    return res.evaluation.data, history, reason


def range_sweep(ev: Evaluator, z, log_T0: float, d_values, starts, s: CodesignSettings, progress,
                desc: str) -> dict:
    """d_R -> Point at the per-target optimal T, marching outwards from the nominal bar
    (each target also warm started from its neighbour's solution and T)."""
    ds = sorted(d_values)
    chains = ([d for d in ds if d >= bt.SWING_D_R], [d for d in reversed(ds) if d < bt.SWING_D_R])
    out, first = {}, None
    for chain, side in zip(chains, (f"d_R >= {bt.SWING_D_R} m", f"d_R < {bt.SWING_D_R} m")):
        prev = first
        for d in progress.bar(chain, f"{desc}, {side}"):
            ev_d = ev.at_target(br.target(d)[None])
            guesses = [u for _, u in starts] + ([] if prev is None else [prev.solution.u])
            log_T = log_T0 if prev is None else prev.log_T
            p = minimise_T(ev_d, best_start(ev_d, z, log_T, guesses), s.T_evals)
            out[d] = p
            first = p if first is None else first
            prev = p if p.ok else prev
    return out


@dataclasses.dataclass(frozen=True)
class CodesignSettings:
    """The settings of the co-design (defaults: the full run; :func:`settings`).

    Attributes:
        num_steps: Euler steps N of the swing.
        max_iter: iLQR iterations per solve.
        tol: iLQR's stationarity tolerance (``ILQROptions.tol``; module docstring: solver tolerance).
        design_iterations: Adam steps on (z, log T).
        lr_design: Adam's initial step size on the log design z.
        lr_T: Adam's initial step size on log T.
        backtracks: step halvings tried before the design path stops.
        T_evals: solves of each 1-D secant search in log T.
        range_d_R: the target bars of the reach range (m).
        fd_rel_step: relative step h of the finite-difference gradient check.
        T_init: the swing time the thesis' design is first solved at (s).
        num_random_starts: smooth random initial command sequences besides zeros and the u1 ramp.
        seed: seed of the random initial command sequences.
        d_L: distance of the bars the swing starts from (m), recorded.
        d_R: distance of the target bar the design is optimised for (m), recorded.
        bound_factors: bounds of each design variable as factors of the thesis' value, recorded.
        T_bounds: bounds of the swing time (s), recorded.
        parametrisation: the optimisation variables, recorded.
        optimiser: the optimiser and its safeguards, recorded.
        start_names: the initial command sequences' names, derived.
    """

    num_steps: int = 400
    max_iter: int = 500
    tol: float = 1e-6
    design_iterations: int = 40
    lr_design: float = 0.05
    lr_T: float = 0.005
    backtracks: int = 4
    T_evals: int = 8
    range_d_R: tuple[float, ...] = tuple(round(float(d), 2) for d in np.linspace(0.38, 0.58, 11))
    fd_rel_step: float = 1e-4
    T_init: float = bt.SWING_T
    num_random_starts: int = 0
    seed: int = 0
    d_L: float = dataclasses.field(default=bt.SWING_D_L, init=False)
    d_R: float = dataclasses.field(default=bt.SWING_D_R, init=False)
    bound_factors: tuple[float, float] = dataclasses.field(default=BOUND_FACTORS, init=False)
    T_bounds: tuple[float, float] = dataclasses.field(default=T_BOUNDS, init=False)
    parametrisation: str = dataclasses.field(default="z = log(d / d_thesis), log T", init=False)
    optimiser: str = dataclasses.field(
        default="optax.adam per group (cosine decay), projected, monotone backtracking", init=False)
    start_names: tuple[str, ...] = dataclasses.field(init=False)

    def __post_init__(self) -> None:
        names = tuple(n for n, _ in swing_starts(self.num_steps, self.num_random_starts, self.seed))
        object.__setattr__(self, "start_names", names)


def settings(quick: bool, seed: int) -> CodesignSettings:
    """The full settings, or the quick ones (few design steps, three bars, for tests)."""
    if quick:
        return CodesignSettings(num_steps=100, max_iter=300, design_iterations=12, lr_design=0.08, lr_T=0.008,
                                backtracks=3, T_evals=5, range_d_R=(0.38, 0.46, 0.58), seed=seed)
    return CodesignSettings(seed=seed)


def thesis_design_point(ev: Evaluator, s: CodesignSettings, guesses) -> tuple[Point, Point]:
    """(1) The thesis' design at its optimal swing time, re-solved there from the guesses.

    Returns (that point, the end of the T search it was re-solved from)."""
    z0 = np.zeros(len(DESIGN_NAMES))
    first = best_start(ev, z0, np.log(s.T_init), guesses)
    if not first.ok:
        raise RuntimeError(f"the thesis' design did not converge (status {first.status})")
    searched = minimise_T(ev, first, s.T_evals)
    initial = best_start(ev, z0, searched.log_T, guesses)
    return (initial if initial.ok else searched), searched  # keep the warm-started one if the fresh solve failed


def optimise_design(ev: Evaluator, initial: Point, s: CodesignSettings, guesses, progress):
    """(2) joint design and T optimisation, (3) T polish, (4) re-solve from the guesses.

    Returns (end of the path, its re-solved point, history rows, why the path stopped)."""
    path_end, history, reason = codesign_path(ev, initial, s, progress)
    final = minimise_T(ev, path_end, s.T_evals)
    if final is not path_end:
        history.append(_row(history[-1]["iteration"] + 1, final, "T polish"))
    return final, best_start(ev, final.z, final.log_T, guesses), history, reason


def range_table(rng: dict, d_values) -> tuple[list[dict], dict]:
    """Both designs across the bars: the JSON rows and their summary (reach intervals)."""
    rows = []
    for d in sorted(d_values):
        a, b = rng["initial"][d], rng["final"][d]
        rows.append({"d_R": d, "cost_initial": a.cost, "cost_final": b.cost, "T_initial": a.T, "T_final": b.T,
                     "miss_initial_m": a.miss, "miss_final_m": b.miss, "converged_initial": a.ok,
                     "converged_final": b.ok})
    better = [r["cost_final"] < r["cost_initial"] for r in rows]
    reach = {}
    for key in ("initial", "final"):
        lo, hi = bt.reach_interval([{"d_R": r["d_R"], "miss_m": r[f"miss_{key}_m"]} for r in rows], bt.SWING_D_R)
        reach[key] = {"min_m": lo, "max_m": hi}
    return rows, {"final_better_at": int(sum(better)), "targets": len(better),
                  "final_better_everywhere": bool(all(better)), "reach": reach, "tolerance_m": bt.REACH_TOLERANCE,
                  "T_mode": "per-target optimal T (secant on dJ*/dlog T)"}


def design_summaries(initial: Point, searched: Point, final: Point, final_re: Point) -> dict:
    """The JSON's "initial" (the thesis' design) and "final" (the co-designed one)."""
    z_lo, z_hi = np.log(BOUND_FACTORS[0]), np.log(BOUND_FACTORS[1])
    at_bound = [("lower" if np.isclose(z, z_lo) else "upper" if np.isclose(z, z_hi) else None) for z in final.z]
    return {
        "initial": {"design": initial.design.tolist(), "cost": initial.cost, "T": initial.T,
                    "cost_resolved": initial.cost, "cost_T_search": searched.cost, "status": initial.status,
                    "miss_m": initial.miss, "cost_terms": cost_terms(initial), "grad_z": initial.g_z.tolist(),
                    "grad_log_T": initial.g_log_T},
        "final": {"design": final.design.tolist(), "cost": final.cost, "T": final.T,
                  "cost_resolved": final_re.cost, "status": final.status, "status_resolved": final_re.status,
                  "miss_m": final_re.miss, "cost_terms": cost_terms(final_re),
                  "design_ratio": np.exp(final.z).tolist(), "at_bound": at_bound, "grad_z": final_re.g_z.tolist(),
                  "grad_log_T": final_re.g_log_T, "improvement": 1.0 - final_re.cost / initial.cost},
    }


def comparison(summary: dict) -> tuple[Quantity, ...]:
    """Our thesis-design swing against the thesis' R3 optimum, then what co-design changes
    (the thesis has no co-design: its column holds the thesis' design)."""
    ini, fin, reach = summary["initial"], summary["final"], summary["range_summary"]["reach"]
    rows = [Quantity("J* of the thesis' design at its optimal T", ini["cost"], THESIS["swing"]["cost"]),
            Quantity("T of the thesis' design", ini["T"], THESIS["swing"]["T"], "s"),
            Quantity("J* co-designed (re-solved)", fin["cost_resolved"]),
            Quantity("J* co-designed (end of the path)", fin["cost"]),
            Quantity("T co-designed", fin["T"], None, "s"),
            Quantity("miss, thesis' design", ini["miss_m"], None, "m"),
            Quantity("miss, co-designed", fin["miss_m"], None, "m")]
    rows += [Quantity(f"J* {term} term, {label}", summary[key]["cost_terms"][term])
             for term in ("tension", "terminal", "control")
             for key, label in (("initial", "thesis' design"), ("final", "co-designed"))]
    rows += [Quantity(f"co-designed {name}", value, THESIS["design"][name], unit)
             for name, unit, value in zip(DESIGN_NAMES, DESIGN_UNITS, fin["design"])]
    bars = [r["d_R"] for r in summary["range"]]
    rows += [Quantity(f"reach {end} d_R, {label} (bars {min(bars):.2f}-{max(bars):.2f} m)", reach[key][f"{end}_m"],
                      None, "m")
             for key, label in (("initial", "thesis' design"), ("final", "co-designed")) for end in ("min", "max")]
    return tuple(rows)


def saved_solution(p: Point, target, x0, params: dict, num_steps: int) -> SavedSolution:
    """A point's swing with exactly the robot, target and T it was solved with."""
    robot = robot_with(jnp.asarray(thesis_design()) * jnp.exp(jnp.asarray(p.z)), params["robot"][0])
    prm = dict(params, robot=(robot,), target=jnp.asarray(target))
    return framework.saved_solution(TASK, {"num_steps": num_steps}, x0, p.solution, prm, [p.T], p.cost)


def figures(history, initial: Point, final_re: Point, range_rows) -> dict:
    def history_png(path):
        plots.plot_history(path, history, DESIGN_NAMES, thesis_design(),
                           title=f"MACCEPA co-design, swing 0.42 -> 0.46 m: J* {initial.cost:.3f} -> "
                                 f"{final_re.cost:.3f} (re-solved)")

    def profiles_png(path):
        plots.plot_profiles(path, {
            f"thesis design (T = {initial.T:.3f} s, J* = {initial.cost:.3f})": {"T": initial.T, **initial.profiles},
            f"co-designed (T = {final_re.T:.3f} s, J* = {final_re.cost:.3f})": {"T": final_re.T,
                                                                                **final_re.profiles}},
            title="Swing 0.42 -> 0.46 m: optimal swings of both designs")

    def range_png(path):
        plots.plot_range(path, range_rows, bt.REACH_TOLERANCE,
                         title="Thesis vs co-designed MACCEPA across bar distances (from d_L = 0.42 m)")

    return {f"{NAME}_history.png": history_png, f"{NAME}_profiles.png": profiles_png, f"{NAME}_range.png": range_png}


def tables(range_rows, checks) -> str:
    """The range and the gradient check, printed after the run's progress lines."""
    rng = comparison_table([(f"{r['d_R']:.2f}", r["cost_initial"], r["cost_final"], r["T_initial"], r["T_final"],
                             r["miss_initial_m"], r["miss_final_m"]) for r in range_rows],
                           header=("d_R (m)", "J* thesis", "J* co-designed", "T thesis (s)", "T co-designed (s)",
                                   "miss thesis (m)", "miss co-designed (m)"))
    grad = comparison_table([(f"dJ*/d{c['variable']} ({c['unit']})", c["ad"], c["fd"], c["rel_err"]) for c in checks],
                            header=("gradient", "implicit AD", "central FD", "rel. error"))
    return rng + "\n" + grad


def compute(s: CodesignSettings, progress) -> framework.ExperimentResult:
    """The schedule of the module docstring. The time to the thesis' design point and the
    run's solve count are its records (``first_point_s``, ``solves``)."""
    t_start = time.perf_counter()
    program = cost_and_gradient(bt.swing_task, ILQROptions(max_iter=s.max_iter, tol=s.tol), num_steps=s.num_steps)
    _, x0, params, _ = bt.swing_task(s.num_steps)
    ev = Evaluator(program, {"target": params["target"]})
    starts = swing_starts(s.num_steps, s.num_random_starts, s.seed)
    guesses = [u for _, u in starts]
    with progress.stage("thesis' design at its optimal T"):
        initial, searched = thesis_design_point(ev, s, guesses)
    records = {"first_point_s": time.perf_counter() - t_start}
    with progress.stage("gradient check"):
        checks = gradient_check(ev, initial, s.fd_rel_step)
    with progress.stage("co-design"):
        final, final_re, history, reason = optimise_design(ev, initial, s, guesses, progress)
    with progress.stage("reach range"):
        rng = {key: range_sweep(ev, p.z, p.log_T, s.range_d_R, starts, s, progress, label)
               for key, p, label in (("initial", initial, "thesis design"), ("final", final_re, "co-designed"))}
    records["solves"] = ev.counter["solves"]
    range_rows, range_summary = range_table(rng, s.range_d_R)
    summary = {"design_names": list(DESIGN_NAMES), "design_units": list(DESIGN_UNITS),
               "design_bounds": [[BOUND_FACTORS[0] * v, BOUND_FACTORS[1] * v] for v in thesis_design()],
               **design_summaries(initial, searched, final, final_re), "history": history, "stop_reason": reason,
               "range": range_rows, "range_summary": range_summary,
               "gradient_check": next(c for c in checks if c["variable"] == CHECK_VARIABLE),
               "gradient_check_all": checks}
    solutions = {"initial": saved_solution(initial, params["target"], x0, params, s.num_steps),
                 "final": saved_solution(final_re, params["target"], x0, params, s.num_steps)}
    solutions.update({f"range_{key}_d{d:.2f}": saved_solution(p, br.target(d)[None], x0, params, s.num_steps)
                      for key, points in rng.items() for d, p in points.items()})
    arrays = {"initial_design": initial.design, "final_design": final.design, "initial_T": initial.T,
              "final_T": final.T}
    return framework.ExperimentResult(summary=summary, comparison=comparison(summary), solutions=solutions,
                                      arrays=arrays, figures=figures(history, initial, final_re, range_rows),
                                      tables=(tables(range_rows, checks),), records=records)


EXPERIMENT = framework.Experiment(
    name=NAME, settings=settings, compute=compute, thesis=THESIS)


def run(out_dir, quick: bool = False, seed: int = 0) -> dict:
    return framework.run(EXPERIMENT, out_dir, quick=quick, seed=seed)
