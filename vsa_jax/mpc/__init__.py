"""Receding-horizon control (model predictive control) with the hybrid iLQR.

The controller re-plans from the measured state every few control periods and applies
the plan's feedback law u = clip(u_bar + L (x - x_bar)) in between. Everything that
changes from one re-plan to the next is a traced array of a fixed shape, so one compiled
program serves every re-plan of every run (new pushes, masses or targets included).

The plan is a *window* over the task's phases
----------------------------------------------
The task is a :class:`~vsa_jax.problem.HybridProblem` with phases j = 0..K, each with its
own (static) step count N_j. A re-plan solves :func:`windowed` (problem): the same phases
and step counts, whose durations are set by :func:`phase_schedule`:

- the phase the plant is in (``current``) gets its remaining time,
  max(T_nominal - elapsed, ``min_remaining``): its N steps get shorter as the phase runs
  out (a shrinking horizon with a fixed number of steps);
- phases that are done drop out: their duration is a negligible 1e-9 s and a mask in
  the parameters (``active``) freezes their dynamics and switches off their via cost and
  their transition map, so the plan starts in the current phase from the measured state;
- later phases keep their nominal durations.

For a task that runs through its phases once (a swing, a sequence of swings) the window
is the whole remaining task and its end is the task's end. For a periodic task
(``MPCOptions.period``, e.g. a gait with a flight and a stance phase), the window holds
at least one cycle and slides: the phase the plant is in is mapped onto the window by its
type (its absolute phase number modulo the period), so after a lift-off the window starts
again at its flight phase, now for the next cycle.

Absolute phases and re-indexing
-------------------------------
The plant reports a :class:`Measurement`: the state, the *absolute* phase it is in (the
number of switches since the start: 0, 1, 2, ...) and the time since it entered it. The
controller follows the plant, not its own clock: the step of the plan it applies is
found from the plant's phase and the time since that phase began (:func:`feedback`). A
switch that comes earlier than planned moves the controller into the plan's next phase
at once (its first step at the event); a late one holds the last step of the current
phase (its end state as the reference) until the event.

Warm start
----------
Each re-plan starts from the previous plan shifted in time (:func:`shift_plan`): a step
of the new window takes the previous plan's control, gains and state at the same time in
the same absolute phase. Steps the previous plan does not cover with an active phase (a
new cycle of a periodic task, for instance) take the reference's control at the same
time in the phase (``Reference``: e.g. the nominal plan of one cycle). The shifted plan
is run as a feedback law on the model from the measured state (:func:`warm_start`), and
the controls it applies start the solve, which runs at most ``ILQROptions.max_iter``
iterations (a fixed budget, so the compute time per re-plan is bounded). For a task with
path, via or terminal constraints the previous plan's multipliers are shifted the same way
(:func:`shift_multipliers`) and start the re-plan's augmented Lagrangian, so a re-plan
does not rebuild its multiplier estimates from zero.

The closed loop
---------------
:func:`run` alternates re-plans with plant segments (the plant simulates the control
periods between two re-plans, its ``replan_every``) in a Python loop over the re-plans:
the re-plan and the plant segment are each one jitted call, and nothing inside a plan or
a segment loops in Python. It times every re-plan: that is the controller's compute
time, measured apart from the simulation of the plant. :func:`time_based_plant` is a
plant for tasks whose phases switch on the clock; plants with state-triggered events
(the hopper) are written against the same interface.
"""

from .closed_loop import execute, run, segment, time_based_plant
from .feedback import feedback, plan_step
from .replan import replan, replan_compile_count, start_plan
from .types import Measurement, MPCOptions, MPCRun, Plan, Reference, TimedPlantState
from .warm_start import shift_multipliers, shift_plan, warm_start
from .window import DONE_DURATION, phase_schedule, window_params, window_position, windowed

__all__ = ["DONE_DURATION", "MPCOptions", "MPCRun", "Measurement", "Plan", "Reference", "TimedPlantState", "execute",
           "feedback", "phase_schedule", "plan_step", "replan", "replan_compile_count", "run", "segment",
           "shift_multipliers", "shift_plan", "start_plan", "time_based_plant", "warm_start", "window_params",
           "window_position", "windowed"]
