"""MJCF models through MuJoCo MJX (vsa_jax.models.mjcf) against the same arm written by hand.

The hand-written arm is the library's own two-link rigid body
(``brachiation.joint_acceleration``) with a MACCEPA and servos on both joints. The tests
that build an MJX model need the optional extra (``pip install vsa_jax[mjx]``) and skip
without it. The MJX solve compiles slowly (about 45 s on two CPU cores), so one module
fixture solves once and the other solve tests reuse its program.
"""

from __future__ import annotations

import importlib.util
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import ILQROptions, compile_count, rollout, single_phase_problem, solve, status_name
from vsa_jax.actuators import DampingParams, MaccepaParams, damping_torque, maccepa_torque, servo_acceleration
from vsa_jax.models import brachiation as br
from vsa_jax.models import mjcf

needs_mjx = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                               reason="MuJoCo MJX is not installed: pip install vsa_jax[mjx] (Python >= 3.11)")

SPRING = MaccepaParams(kappa_s=771.0, B=0.03, C=0.125, r_d=0.01)
# arm2.xml's links and joint damping, as the hand-written model's parameters
LINKS = br.LinkParams(m=np.array([0.6, 0.3]), I=np.array([0.006, 0.002]), l=np.array([0.3, 0.25]),
                      lc=np.array([0.15, 0.12]), d=np.array([0.02, 0.01]))
HAND = br.BrachiationParams(links=LINKS, maccepa=SPRING, servo_a=np.array([20.0, 25.0]))
N, T = 60, jnp.array([0.6])
TARGET = jnp.array([0.4, 0.3])
OPTIONS = ILQROptions(max_iter=200, tol=1e-9)
FOREARM = 2  # body index of the forearm in arm2.xml (0: world, 1: upper arm)


def hand_dynamics(x, u, p: br.BrachiationParams):
    """The arm by hand: x = (q (2,), q' (2,), qm (4,), qm' (4,)), u = (u1, u2) per joint."""
    q, qd, qm, qm_d = x[0:2], x[2:4], x[4:8], x[8:12]
    tau = jnp.stack([maccepa_torque(q[0], qm[0], qm[1], p.maccepa), maccepa_torque(q[1], qm[2], qm[3], p.maccepa)])
    qdd = br.joint_acceleration(q, qd, tau, p)
    return jnp.concatenate([qd, qdd, qm_d, servo_acceleration(qm, qm_d, u, jnp.repeat(p.servo_a, 2))])


def running_cost(x, u, prm):
    return 1e-2 * u @ u


def terminal_cost(x, prm):
    e = x[0:2] - prm["target"]
    return 100.0 * (e @ e + 0.1 * x[2:4] @ x[2:4])


def with_forearm_mass(model, mass):
    masses = np.array(model.params.body_mass)
    masses[FOREARM] = mass
    return model.params._replace(body_mass=masses)


def with_kappa(params, kappa):
    acts = {k: v._replace(maccepa=v.maccepa._replace(kappa_s=kappa)) for k, v in params.actuators.items()}
    return params._replace(actuators=acts)


@pytest.fixture(scope="module")
def arm():
    return mjcf.from_mjcf(mjcf.ARM2_XML, {"shoulder": mjcf.MaccepaServo(SPRING, 20.0),
                                          "elbow": mjcf.MaccepaServo(SPRING, 25.0)})


@pytest.fixture(scope="module")
def reaching(arm):
    """Both problems, the start, the initial controls and the solutions at the defaults."""
    def mjx_dyn(x, u, prm):
        return arm.dynamics(x, u, prm["robot"])

    def hand_dyn(x, u, prm):
        return hand_dynamics(x, u, prm["robot"])

    problems = {name: single_phase_problem(f, N, running_cost, terminal_cost, arm.state_dim, arm.control_dim,
                                           arm.u_min, arm.u_max, integrator=arm.integrator)
                for name, f in (("mjx", mjx_dyn), ("hand", hand_dyn))}
    x0 = arm.state(jnp.zeros(2))
    u0 = jnp.broadcast_to(jnp.array([0.0, 0.8, 0.0, 0.8]), (N, 4))
    robot = {"mjx": arm.params, "hand": HAND}
    sols = {name: solve(problems[name], x0, u0, {"robot": robot[name], "target": TARGET}, T, options=OPTIONS)
            for name in problems}
    return problems, x0, u0, sols


def test_missing_mujoco_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)
    monkeypatch.setitem(sys.modules, "mujoco.mjx", None)
    with pytest.raises(ImportError, match=r"pip install vsa_jax\[mjx\]"):
        mjcf.from_mjcf(mjcf.ARM2_XML)


@needs_mjx
def test_layout_names_bounds_and_integrator(arm):
    assert arm.state_dim == 12 and arm.control_dim == 4 and arm.nq == 2
    assert arm.joint_names == ("shoulder", "elbow") and arm.body_names == ("world", "upper_arm", "forearm")
    assert arm.state_names[:4] == ("shoulder", "elbow", "shoulder'", "elbow'")
    assert arm.state_names[4:8] == ("shoulder.qm1", "shoulder.qm2", "elbow.qm1", "elbow.qm2")
    assert arm.control_names == ("shoulder.u1", "shoulder.u2", "elbow.u1", "elbow.u2")
    np.testing.assert_array_equal(arm.u_min, [-np.pi / 2, 0.0, -np.pi / 2, 0.0])
    assert arm.integrator.position_index == (0, 1, 4, 5, 6, 7)
    assert arm.integrator.velocity_index == (2, 3, 8, 9, 10, 11)
    np.testing.assert_array_equal(arm.params.body_mass, [0.0, 0.6, 0.3])
    np.testing.assert_array_equal(arm.state(jnp.array([0.3, 2.0])), [0.3, 2.0, 0, 0, 0.3, 0, np.pi / 2, 0, 0, 0, 0, 0])


@needs_mjx
def test_dynamics_match_the_hand_written_arm_also_at_new_masses(arm):
    rng = np.random.default_rng(3)
    xs = jnp.asarray(rng.uniform(-1.0, 1.0, (8, 12)))
    us = jnp.asarray(rng.uniform(-1.0, 1.0, (8, 4)))
    f = jax.jit(jax.vmap(arm.dynamics, in_axes=(0, 0, None)))
    np.testing.assert_allclose(f(xs, us, arm.params), jax.vmap(hand_dynamics, in_axes=(0, 0, None))(xs, us, HAND),
                               rtol=0, atol=1e-10)
    # a new forearm mass and inertia, and a new spring: traced values, written into the MJX model
    inertia = arm.params.body_inertia.copy()
    inertia[FOREARM] = [0.004, 0.004, 0.0002]
    params = with_kappa(with_forearm_mass(arm, 0.45), 600.0)._replace(body_inertia=inertia)
    hand = HAND._replace(links=LINKS._replace(m=np.array([0.6, 0.45]), I=np.array([0.006, 0.004])),
                         maccepa=SPRING._replace(kappa_s=600.0))
    np.testing.assert_allclose(f(xs, us, params), jax.vmap(hand_dynamics, in_axes=(0, 0, None))(xs, us, hand),
                               rtol=0, atol=1e-10)


@needs_mjx
def test_torque_and_variable_damping_joints():
    model = mjcf.from_mjcf(mjcf.ARM2_XML, {"shoulder": mjcf.Torque(limit=2.0),
                                           "elbow": mjcf.VariableDamping(DampingParams(0.0, 0.1))})
    assert model.state_dim == 4 and model.control_names == ("shoulder.tau", "elbow.u3")
    np.testing.assert_array_equal(model.u_min, [-2.0, 0.0])
    np.testing.assert_array_equal(model.u_max, [2.0, 1.0])
    x, u = jnp.array([0.3, -0.4, 0.7, -1.1]), jnp.array([0.5, 0.6])
    tau = jnp.stack([u[0], damping_torque(x[3], u[1], DampingParams(0.0, 0.1))])
    expected = jnp.concatenate([x[2:], br.joint_acceleration(x[:2], x[2:], tau, HAND)])
    np.testing.assert_allclose(jax.jit(model.dynamics)(x, u, model.params), expected, rtol=0, atol=1e-10)


@needs_mjx
@pytest.mark.slow
def test_reaching_converges_to_the_hand_written_optimum(reaching):
    _, _, _, sols = reaching
    for name, sol in sols.items():
        assert status_name(sol.status) == "converged", name
    np.testing.assert_allclose(sols["mjx"].u, sols["hand"].u, rtol=0, atol=1e-6)
    np.testing.assert_allclose(sols["mjx"].x, sols["hand"].x, rtol=0, atol=1e-6)
    assert abs(float(sols["mjx"].cost - sols["hand"].cost)) < 1e-6
    np.testing.assert_allclose(sols["mjx"].x[-1, :2], TARGET, atol=2e-3)


@needs_mjx
@pytest.mark.slow
def test_a_new_mass_does_not_recompile_and_moves_the_optimum_as_by_hand(arm, reaching):
    problems, x0, u0, sols = reaching
    before = compile_count()
    heavy = solve(problems["mjx"], x0, u0, {"robot": with_forearm_mass(arm, 0.45), "target": TARGET}, T,
                  options=OPTIONS)
    hand = solve(problems["hand"], x0, u0, {"robot": HAND._replace(links=LINKS._replace(m=np.array([0.6, 0.45]))),
                                            "target": TARGET}, T, options=OPTIONS)
    assert compile_count() == before
    assert status_name(heavy.status) == "converged"
    assert float(jnp.max(jnp.abs(heavy.u - sols["mjx"].u))) > 1e-3
    np.testing.assert_allclose(heavy.u, hand.u, rtol=0, atol=1e-6)


@needs_mjx
@pytest.mark.slow
def test_optimal_cost_gradient_in_the_spring_constant_matches_re_solves(arm, reaching):
    """dJ*/d kappa_s: by the envelope theorem the rollout gradient at the optimal controls
    (reverse mode through MJX), against central differences of converged re-solves."""
    problems, x0, u0, sols = reaching

    def cost_at(kappa, u):
        return rollout(problems["mjx"], x0, u, {"robot": with_kappa(arm.params, kappa), "target": TARGET}, T)[2]

    grad = jax.grad(cost_at)(jnp.asarray(771.0), sols["mjx"].u)
    h = 2.0
    costs = [solve(problems["mjx"], x0, u0, {"robot": with_kappa(arm.params, k), "target": TARGET}, T,
                   options=OPTIONS).cost for k in (771.0 - h, 771.0 + h)]
    fd = (costs[1] - costs[0]) / (2 * h)
    assert abs(float(grad)) > 1e-7
    np.testing.assert_allclose(grad, fd, rtol=1e-4)


ARM_BODY = '<body name="{name}" pos="0 0 -0.3"><joint name="{joint}" {joint_attrs}/>' \
           '<inertial pos="0 0 -0.1" mass="0.2" diaginertia="1e-3 1e-3 1e-3"/>{geom}{inner}</body>'


def one_body(joint_attrs='type="hinge" axis="0 -1 0"', geom="", extra=""):
    body = ARM_BODY.format(name="link", joint="j", joint_attrs=joint_attrs, geom=geom, inner="")
    return f"<mujoco><worldbody>{extra}{body}</worldbody></mujoco>"


@needs_mjx
def test_named_errors():
    with pytest.raises(mjcf.UnknownJointError, match=r"actuators\['wrist'\].*joints: shoulder, elbow"):
        mjcf.from_mjcf(mjcf.ARM2_XML, {"wrist": mjcf.Torque()})
    with pytest.raises(mjcf.UnsupportedJointError, match=r"hinge and slide joints only.*'j' \(ball\)"):
        mjcf.from_mjcf(one_body('type="ball"'))
    with pytest.raises(mjcf.UnsupportedJointError, match=r"'j' \(free\)"):
        mjcf.from_mjcf(one_body('type="free"'))
    with pytest.raises(mjcf.MJCFConstraintError, match=r"joint limits on 'j'"):
        mjcf.from_mjcf(one_body('type="hinge" axis="0 1 0" limited="true" range="-1 1"'))
    floor = '<geom name="floor" type="plane" size="1 1 0.1"/>'
    with pytest.raises(mjcf.MJCFConstraintError, match=r"1 geom pairs that can collide.*'floor' and 'ball'"):
        mjcf.from_mjcf(one_body(geom='<geom name="ball" type="sphere" size="0.05"/>', extra=floor))
    # the same model with contacts disabled is accepted
    no_contact = one_body(geom='<geom name="ball" type="sphere" size="0.05"/>', extra=floor).replace(
        "<mujoco>", '<mujoco><option><flag contact="disable"/></option>')
    assert mjcf.from_mjcf(no_contact).state_dim == 2
    with pytest.raises(mjcf.MJCFConstraintError, match="MuJoCo actuators"):
        mjcf.from_mjcf(one_body().replace("</mujoco>", '<actuator><motor joint="j"/></actuator></mujoco>'))
    with pytest.raises(FileNotFoundError, match="xml_or_path 'no/such/arm.xml'"):
        mjcf.from_mjcf("no/such/arm.xml")
    with pytest.raises(mjcf.MJCFError, match="cannot load the MJCF string"):
        mjcf.from_mjcf("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(TypeError, match="actuators must be a mapping"):
        mjcf.from_mjcf(mjcf.ARM2_XML, [mjcf.Torque()])
    with pytest.raises(ValueError, match=r"actuators\['elbow'\].limit must be > 0"):
        mjcf.from_mjcf(mjcf.ARM2_XML, {"elbow": mjcf.Torque(limit=0.0)})


@needs_mjx
def test_refuses_a_non_cpu_backend(monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    with pytest.raises(mjcf.MJCFBackendError, match="default backend is 'gpu'.*JAX_PLATFORMS=cpu"):
        mjcf.from_mjcf(mjcf.ARM2_XML)
