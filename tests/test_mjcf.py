"""MJCF models through MuJoCo MJX (vsa_jax.models.mjcf) against the same arm written by hand.

The hand-written arm is the library's own two-link rigid body
(``brachiation.joint_acceleration``) with a MACCEPA and servos on both joints. The tests
that build an MJX model need the optional extra (``pip install vsa_jax[mjx]``) and skip
without it. The MJX solve compiles slowly (about 40 s on two CPU cores), so one module
fixture solves once and the other solve tests reuse its program.
"""

from __future__ import annotations

import importlib.util
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsa_jax import compile_count, solve, status_name
from vsa_jax.actuators import DampingParams, damping_torque
from vsa_jax.experiments import framework
from vsa_jax.experiments import mjcf as ex
from vsa_jax.models import brachiation as br
from vsa_jax.models import mjcf
from vsa_jax.tasks import mjcf as tm

needs_mjx = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                               reason="MuJoCo MJX is not installed: pip install vsa_jax[mjx] (Python >= 3.11)")

SPRING, HAND = tm.SPRING, tm.HAND
LINKS = HAND.links
SETTINGS = ex.settings(quick=True, seed=0)
TARGET = jnp.asarray(SETTINGS.target)
FOREARM = 2  # body index of the forearm in arm2.xml (0: world, 1: upper arm)


def with_forearm_mass(model, mass):
    masses = np.array(model.params.body_mass)
    masses[FOREARM] = mass
    return model.params._replace(body_mass=masses)


@pytest.fixture(scope="module")
def arm():
    return tm.arm_model()


@pytest.fixture(scope="module")
def reaching(arm):
    """The solutions of both backends at the defaults (compiles the two solve programs)."""
    sols = {}
    for backend in tm.ARM_BACKENDS:
        case = ex.reaching_case(SETTINGS, backend)
        sols[backend] = solve(*case[:5], options=case[5])
    return sols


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
    np.testing.assert_allclose(f(xs, us, arm.params), jax.vmap(tm.hand_dynamics, in_axes=(0, 0, None))(xs, us, HAND),
                               rtol=0, atol=1e-10)
    # a new forearm mass and inertia, and a new spring: traced values, written into the MJX model
    inertia = arm.params.body_inertia.copy()
    inertia[FOREARM] = [0.004, 0.004, 0.0002]
    params = tm.with_spring_constant(with_forearm_mass(arm, 0.45), 600.0)._replace(body_inertia=inertia)
    hand = HAND._replace(links=LINKS._replace(m=np.array([0.6, 0.45]), I=np.array([0.006, 0.004])),
                         maccepa=SPRING._replace(kappa_s=600.0))
    np.testing.assert_allclose(f(xs, us, params), jax.vmap(tm.hand_dynamics, in_axes=(0, 0, None))(xs, us, hand),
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
    for name, sol in reaching.items():
        assert status_name(sol.status) == "converged", name
    np.testing.assert_allclose(reaching["mjx"].u, reaching["hand"].u, rtol=0, atol=1e-6)
    np.testing.assert_allclose(reaching["mjx"].x, reaching["hand"].x, rtol=0, atol=1e-6)
    assert abs(float(reaching["mjx"].cost - reaching["hand"].cost)) < 1e-6
    np.testing.assert_allclose(reaching["mjx"].x[-1, :2], TARGET, atol=2e-3)


@needs_mjx
@pytest.mark.slow
def test_a_new_mass_does_not_recompile_and_moves_the_optimum_as_by_hand(arm, reaching):
    before = compile_count()
    heavy = ex.reaching_case(SETTINGS, "mjx", with_forearm_mass(arm, 0.45))
    heavy = solve(*heavy[:5], options=heavy[5])
    hand = ex.reaching_case(SETTINGS, "hand", HAND._replace(links=LINKS._replace(m=np.array([0.6, 0.45]))))
    hand = solve(*hand[:5], options=hand[5])
    assert compile_count() == before
    assert status_name(heavy.status) == "converged"
    assert float(jnp.max(jnp.abs(heavy.u - reaching["mjx"].u))) > 1e-3
    np.testing.assert_allclose(heavy.u, hand.u, rtol=0, atol=1e-6)


@needs_mjx
@pytest.mark.slow
def test_experiment_rows_and_the_spring_gradient_against_re_solves(reaching, tmp_path):
    """dJ*/d kappa_s through MJX (the envelope theorem's rollout gradient at the optimal
    controls) against central differences of converged re-solves, in the experiment's run."""
    before = compile_count()
    summary = ex.run(tmp_path, quick=True)
    assert compile_count() == before  # the solves reuse the fixture's programs
    rows = {r["backend"]: r for r in summary["rows"]}
    assert set(rows) == {"mjx", "hand"}
    for r in rows.values():
        assert set(r) == {"model", "backend", "iterations", "solve_s", "per_iteration_ms", "compile_s", "cost",
                          "status"}
        assert r["status"] == "converged" and r["model"] == "arm2" and r["iterations"] > 1
        assert r["per_iteration_ms"] > 0.0
    assert abs(rows["mjx"]["cost"] - rows["hand"]["cost"]) < 1e-6
    assert summary["max_control_difference"] < 1e-6
    grad = summary["spring_gradient"]
    assert abs(grad["central_difference"]) > 1e-7 and grad["implicit"] is None
    np.testing.assert_allclose(grad["envelope"], grad["central_difference"], rtol=1e-4)
    assert (tmp_path / "mjcf.json").is_file() and (tmp_path / "mjcf_reach.png").is_file()
    # The saved solutions replay, open loop through the rebuilt tasks, to the reported costs.
    for backend, (replayed, reported) in framework.replay(tmp_path, "mjcf").items():
        assert reported == rows[backend]["cost"]
        np.testing.assert_allclose(replayed, reported, rtol=1e-12)


CART_POLE = """<mujoco><option gravity="0 0 -9.81"/><worldbody>
  <body name="cart"><joint name="slider" type="slide" axis="1 0 0" damping="0.1"/>
    <inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>
    <body name="pole"><joint name="hinge" type="hinge" axis="0 1 0" armature="0.001"/>
      <inertial pos="0 0 0.3" mass="0.2" diaginertia="0.006 0.006 0.0001"/></body></body>
</worldbody></mujoco>"""


@needs_mjx
def test_slide_joint_and_passive_hinge_match_mujocos_c_code():
    import mujoco

    model = mjcf.from_mjcf(CART_POLE, {"slider": mjcf.Torque(limit=10.0)})
    assert model.state_dim == 4 and model.control_names == ("slider.tau",)
    assert model.integrator.position_index == (0, 1) and model.integrator.velocity_index == (2, 3)
    x, u = np.array([0.2, 0.7, -0.3, 1.1]), np.array([2.5])
    data = mujoco.MjData(model.mj_model)
    data.qpos[:], data.qvel[:], data.qfrc_applied[:] = x[:2], x[2:], [u[0], 0.0]
    mujoco.mj_forward(model.mj_model, data)
    np.testing.assert_allclose(jax.jit(model.dynamics)(jnp.asarray(x), jnp.asarray(u), model.params),
                               np.concatenate([x[2:], data.qacc]), rtol=0, atol=1e-12)
    with pytest.raises(mjcf.UnsupportedJointError, match=r"actuators\['slider'\]: a MaccepaServo drives a hinge"):
        mjcf.from_mjcf(CART_POLE, {"slider": mjcf.MaccepaServo()})


ARM_BODY = '<body name="{name}" pos="0 0 -0.3"><joint name="{joint}" {joint_attrs}/>' \
           '<inertial pos="0 0 -0.1" mass="0.2" diaginertia="1e-3 1e-3 1e-3"/>{geom}{inner}</body>'


def one_body(joint_attrs='type="hinge" axis="0 -1 0"', geom="", extra=""):
    body = ARM_BODY.format(name="link", joint="j", joint_attrs=joint_attrs, geom=geom, inner="")
    return f"<mujoco><worldbody>{extra}{body}</worldbody></mujoco>"


@needs_mjx
def test_named_errors():
    with pytest.raises(mjcf.UnknownJointError, match=r"actuators\['wrist'\].*joints: shoulder, elbow"):
        mjcf.from_mjcf(mjcf.ARM2_XML, {"wrist": mjcf.Torque()})
    # ball and free joints are taken (tests/test_mjcf_quaternion.py); what they cannot carry is refused
    assert (mjcf.from_mjcf(one_body('type="ball"')).state_dim, mjcf.from_mjcf(one_body('type="free"')).state_dim) \
        == (7, 13)
    with pytest.raises(mjcf.UnsupportedJointError, match=r"actuators\['j'\]: a MaccepaServo drives a hinge joint, "
                                                         r"'j' is a ball"):
        mjcf.from_mjcf(one_body('type="ball"'), {"j": mjcf.MaccepaServo()})
    with pytest.raises(mjcf.UnsupportedJointError, match=r"actuators\['j'\]: 'j' is a free joint \(a floating base\)"):
        mjcf.from_mjcf(one_body('type="free"'), {"j": mjcf.Torque()})
    with pytest.raises(mjcf.MJCFConstraintError, match=r"joint limits on 'j'"):
        mjcf.from_mjcf(one_body('type="hinge" axis="0 1 0" limited="true" range="-1 1"'))
    floor = '<geom name="floor" type="plane" size="1 1 0.1"/>'
    ball = one_body(geom='<geom name="ball" type="sphere" size="0.05"/>', extra=floor)
    with pytest.raises(mjcf.MJCFConstraintError,
                       match=r"1 geom pairs that can collide.*'floor' and 'ball'; pass contacts=True"):
        mjcf.from_mjcf(ball)
    # contacts on request: one solver iteration; the other constraints stay refused
    assert mjcf.from_mjcf(ball, contacts=True).mj_model.opt.iterations == 1
    with pytest.raises(mjcf.MJCFConstraintError, match=r"constraint-free models .*joint limits on 'j'"):
        mjcf.from_mjcf(one_body('type="hinge" axis="0 1 0" limited="true" range="-1 1"', extra=floor),
                       contacts=True)
    with pytest.raises(TypeError, match="from_mjcf: contacts must be True or False, got 'yes'"):
        mjcf.from_mjcf(ball, contacts="yes")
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


@needs_mjx
@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("VSA_JAX_CONTACT_TESTS") != "1",
                    reason="the contact model compiles for about a minute: set VSA_JAX_CONTACT_TESTS=1 to run it")
def test_leg_contact_dynamics_and_gradients_in_and_out_of_contact():
    """leg2.xml with contacts: MuJoCo's C accelerations, reverse mode = forward mode, no
    gradient of the contact before touchdown. One program (about 40 s to compile here)."""
    import mujoco

    leg = mjcf.from_mjcf(mjcf.LEG2_XML, {"hip": mjcf.Torque(5.0), "knee": mjcf.Torque(5.0)}, contacts=True)
    u, direction = jnp.array([0.3, -0.4]), jnp.array([1.0, -0.5, 0.3, 0.2, 0.1, -0.4])

    def hip_acc(x):
        return leg.dynamics(x, u, leg.params)[3]

    @jax.jit
    def evaluate(x):
        tangent = jax.jvp(hip_acc, (x,), (direction,))[1]
        return leg.dynamics(x, u, leg.params), jax.grad(hip_acc)(x), tangent

    reference = mujoco.MjModel.from_xml_path(mjcf.LEG2_XML)  # MuJoCo's default solver iterations
    qvel = np.array([-0.3, 0.2, -0.1])
    for hip_z, touching in ((-0.025, True), (0.01, False)):  # the foot 2 mm in, 33 mm above
        x = leg.state(jnp.array([hip_z, 0.1, -0.2]), jnp.asarray(qvel))
        xdot, grad, tangent = evaluate(x)
        data = mujoco.MjData(reference)
        data.qpos[:], data.qvel[:], data.qfrc_applied[:] = x[:3], qvel, [0.0, *np.asarray(u)]
        mujoco.mj_forward(reference, data)
        assert data.ncon == int(touching)
        np.testing.assert_allclose(xdot[3:], data.qacc, rtol=0, atol=1e-10)
        assert np.all(np.isfinite(grad))
        np.testing.assert_allclose(grad @ direction, tangent, rtol=1e-10)
        if touching:  # the contact pushes back harder the deeper the foot
            assert grad[0] < -100.0
        else:  # zero up to rounding in the rigid-body terms (hip_z enters them only as an offset)
            assert abs(grad[0]) < 1e-12


@needs_mjx
def test_leg_tasks_kinematics_and_flight_model_match_mujoco():
    """The leg tasks' foot clearance is MuJoCo's (the foot geom's height minus its radius),
    and the flight phase's leg (contacts off) has MuJoCo's contact-free accelerations."""
    import mujoco

    reference = mujoco.MjModel.from_xml_path(mjcf.LEG2_XML)
    data = mujoco.MjData(reference)
    foot = mujoco.mj_name2id(reference, mujoco.mjtObj.mjOBJ_GEOM, "foot")
    flight = tm.leg_model(False)
    assert flight.mj_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    step = jax.jit(lambda x, u: flight.dynamics(x, u, flight.params))
    for qpos in (tm.LEG_START, (0.05, -0.4, 0.9), (0.2, 1.2, -2.0)):
        data.qpos[:], data.qvel[:], data.qfrc_applied[:] = qpos, (0.3, -1.0, 2.0), (0.0, 1.5, -2.5)
        mujoco.mj_forward(reference, data)
        x = flight.state(jnp.asarray(qpos), jnp.asarray(data.qvel))
        np.testing.assert_allclose(tm.foot_clearance(x), data.geom_xpos[foot, 2] - tm.LEG_FOOT_RADIUS, atol=1e-14)
        if data.ncon == 0:  # in the air: the same accelerations with or without contacts
            np.testing.assert_allclose(step(x, jnp.array([1.5, -2.5]))[3:], data.qacc, rtol=0, atol=1e-10)
    np.testing.assert_allclose(tm.foot_clearance(tm.leg_model(True).state(jnp.asarray(tm.LEG_START))), -0.006,
                               atol=1e-4)  # the start stands 6 mm in the plane


@needs_mjx
@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("VSA_JAX_CONTACT_TESTS") != "1",
                    reason="the contact tasks compile for minutes: set VSA_JAX_CONTACT_TESTS=1 to run them")
def test_contact_experiment_push_off_converges_and_everything_replays(tmp_path):
    from vsa_jax.experiments import mjcf_contact

    summary = mjcf_contact.run(tmp_path, quick=True)
    rows = {r["task"]: r for r in summary["rows"]}
    assert set(rows) == {"push-off", "jump-1-phase", "jump-2-phases"}
    assert rows["push-off"]["status"] == "converged"
    assert rows["push-off"]["final_clearance_mm"] < 0.0  # the foot stays in the plane
    for r in rows.values():
        assert r["qacc_vs_mujoco_one_iteration"] < 1e-8
    for task in ("push-off", "jump-2-phases"):  # the foot presses without sliding: one iteration is exact
        assert rows[task]["qacc_vs_mujoco_converged"] < 1e-8
    assert (tmp_path / "mjcf_contact.png").is_file()
    for key, (replayed, reported) in framework.replay(tmp_path, "mjcf_contact").items():
        np.testing.assert_allclose(replayed, reported, rtol=1e-10, err_msg=key)


@needs_mjx
def test_a_model_built_while_a_caller_traces_holds_no_tracer():
    """from_mjcf called inside a jit (as by a problem function that builds its model
    lazily) returns a model whose dynamics work in later traces too."""
    built = {}

    @jax.jit
    def inside(x):
        built["model"] = mjcf.from_mjcf(mjcf.ARM2_XML, {"elbow": mjcf.Torque(1.0)})
        return built["model"].dynamics(x, jnp.ones(1), built["model"].params)

    x = jnp.array([0.2, -0.3, 0.5, 0.1])
    first = inside(x)
    model = built["model"]
    again = jax.jit(lambda x: model.dynamics(x, jnp.ones(1), model.params))(x)
    np.testing.assert_allclose(again, first, rtol=0, atol=1e-12)
