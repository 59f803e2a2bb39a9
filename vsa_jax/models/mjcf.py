"""Robots from MJCF files: MuJoCo MJX rigid-body dynamics under vsa_jax's actuator models.

:func:`from_mjcf` reads a MuJoCo model (an MJCF file or string), and returns an
:class:`MJCFModel`: the continuous dynamics ``f(x, u, params) -> x'`` a
:class:`vsa_jax.Phase` takes, the state and control sizes and bounds, a semi-implicit
Euler integrator, default parameters and names. MJX (``mujoco.mjx``, the optional extra
``pip install vsa_jax[mjx]``, Python >= 3.11) computes the joint accelerations of the
rigid-body tree; each joint is driven by one of the library's actuator models from
:mod:`vsa_jax.actuators`, chosen per joint:

- :class:`MaccepaServo`: a MACCEPA (4.34) whose two motors (equilibrium angle qm1 and
  pre-tension qm2) follow critically damped servos (4.7); optionally a variable damper
  (3.11) on the same joint. Controls (u1, u2) or (u1, u2, u3); four motor states.
- :class:`VariableDamping`: a passive joint with a variable damper, tau = -b(u3) q'
  (on a ball joint isotropic, tau = -b(u3) ω). Control u3 in [0, 1].
- :class:`Torque`: a torque source, control tau in [-limit, limit] N m (on a ball joint
  three controls, the torque's components along the joint's local axes, each in
  [-limit, limit]).

A joint not named in ``actuators`` is passive (only the MJCF's own joint damping,
stiffness and armature act on it). Hinge, slide, ball and free joints are supported; a
free joint (a floating base) is always passive.

Layout. x = (qpos (nq), qvel (nv), qm (2 k), qm' (2 k)) with MuJoCo's qpos and qvel, k the
number of joints that carry a :class:`MaccepaServo` and the motor angles in joint order
(qm1, qm2 per MACCEPA joint); u = the controls of the actuated joints in joint order.
Hinges and slides have one entry in qpos and one in qvel (nq = nv for a model of only
those). A ball joint has a unit quaternion (w, x, y, z) in qpos and its angular velocity
in the joint's local (child body) frame in qvel; a free joint has its position (world
frame) and a unit quaternion in qpos, its linear velocity (world frame) and its local
angular velocity in qvel. ``MJCFModel.state_names`` and ``control_names`` spell the
layout out (``'ball.qw'``, ..., ``"ball.rx'"``: the rate of rotation about the local x
axis).

Dynamics and integrator. ``f(x, u, p)`` is the time derivative of x: qvel for hinges and
slides, q ⊗ (0, ω) / 2 (:func:`vsa_jax.integrators.quaternion_rate`) for a quaternion,
then MJX's qacc and the motor rates. ``MJCFModel.integrator`` is a
:class:`vsa_jax.integrators.SemiImplicitEuler` that steps the quaternions on the unit
sphere (``quaternion_index``): qvel+ = qvel + h qacc, then qpos+ = MuJoCo's
``mj_integratePos(qpos, qvel+, h)``, the steps of ``mj_step`` with the Euler integrator
when no joint damping is integrated implicitly. Explicit :class:`~vsa_jax.integrators.Euler`
or :class:`~vsa_jax.integrators.RK4` also step such a model consistently (they integrate
the quaternion rate) but let the quaternion's norm drift from 1; MJX normalises the
quaternion before use, so the dynamics do not depend on its norm, but a cost on the raw
quaternion does. A cost on an orientation: write the distance to a target q* as
|q|^2 - (q·q*)^2, which equals 1 - (q·q*)^2 on the unit sphere but is convex in R^4 (the
Hessian of 1 - (q·q*)^2 there, -2 q* q*^T, is not, and iLQR uses it).

Parameters. ``MJCFModel.params`` is an :class:`MJCFParams`: the body masses and
principal inertias, written into the MJX model inside the dynamics, and the actuator
parameters per joint name. All are traced: a new mass or spring constant never
recompiles, and the solver's implicit gradients reach them.

Limits (each refused with an :class:`MJCFError` subclass naming the cause)
--------------------------------------------------------------------------
- Actuators per joint type (:class:`UnsupportedJointError` otherwise): a
  :class:`MaccepaServo` on a hinge only; :class:`Torque` and :class:`VariableDamping` on
  hinges, slides and ball joints; a free joint passive.
- Constraint-free models: no joint limits, equality constraints, friction loss, tendons
  or MuJoCo actuators (:class:`MJCFConstraintError`). Contacts (geom pairs that could
  collide, explicit pairs) are refused too unless ``from_mjcf(..., contacts=True)``:
  then MuJoCo's soft contacts act inside a phase, its constraint solver at one iteration
  so that reverse mode works (:data:`LEG2_XML` is such a model). Geoms for display take
  ``contype="0" conaffinity="0"``, or the model disables contacts with
  ``<option><flag contact="disable"/></option>``.
- float64 on the CPU only: :class:`MJCFBackendError` when JAX's default backend is not
  the CPU (the accuracy of MJX in float64 has been checked on the CPU only; run with
  ``JAX_PLATFORMS=cpu``).
- A new body mass or inertia in ``params`` changes the mass matrix and the gravity
  forces (MJX recomputes them from ``body_mass`` and ``body_inertia`` at every call), but
  not MuJoCo's precomputed constants (``body_subtreemass``, ``dof_invweight0``,
  ``body_invweight0``, ``stat.meanmass``): those scale constraint softness and
  visualisation only; a contact-free model uses neither, a model with contacts keeps
  the file's constraint softness scaling. The COM positions
  (``body_ipos``) and inertia frames stay those of the file.
- The MJCF's ``timestep`` and integrator are not used: the step is the phase's duration
  over its steps, the integrator :class:`vsa_jax.integrators.SemiImplicitEuler` (MuJoCo's
  Euler step; MuJoCo's implicit treatment of joint damping is not reproduced, so with
  ``damping`` in the MJCF the steps differ from ``mj_step``'s by O(h^2) per step).

Units: SI (rad or m, kg, kg m^2, N m or N), as in MuJoCo and :mod:`vsa_jax.actuators`.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vsa_jax.actuators import DampingParams, MaccepaParams, damping_torque, maccepa_torque, servo_acceleration
from vsa_jax.arraytypes import Array, ArrayLike
from vsa_jax.checks import ArgumentTypeError, describe, option_bool
from vsa_jax.integrators import SemiImplicitEuler, quaternion_rate

__all__ = [
    "ARM2_XML", "LEG2_XML", "MJCFBackendError", "MJCFConstraintError", "MJCFError", "MJCFModel", "MJCFParams",
    "MaccepaServo", "Torque", "UnknownJointError", "UnsupportedJointError", "VariableDamping", "from_mjcf",
]

#: The planar two-link arm shipped with the package (hanging in the x-z plane, two hinges).
ARM2_XML = str(Path(__file__).resolve().parent / "data" / "arm2.xml")
#: A planar leg with a sphere foot over a ground plane (slide hip_z, hinges hip and knee):
#: build it with ``contacts=True``.
LEG2_XML = str(Path(__file__).resolve().parent / "data" / "leg2.xml")

_INSTALL = "pip install vsa_jax[mjx]"


class MJCFError(ValueError):
    """An MJCF model or an ``actuators`` choice that :func:`from_mjcf` cannot take."""


class UnsupportedJointError(MJCFError):
    """An actuator on a joint it cannot drive (a MaccepaServo on a slide or ball joint,
    any actuator on a free joint)."""


class UnknownJointError(MJCFError):
    """A name in ``actuators`` that is no joint of the model."""


class MJCFConstraintError(MJCFError):
    """The model has constraints (contacts, joint limits, ...) or its own MuJoCo actuators."""


class MJCFBackendError(MJCFError):
    """JAX's default backend is not the CPU (float64 MJX is supported on the CPU only)."""


class MaccepaServo(NamedTuple):
    """A MACCEPA joint (4.34) with two servo motors (4.7), optionally variable damping (3.11).

    Attributes:
        maccepa: MaccepaParams (traced).
        servo_a: servo bandwidth (rad/s), scalar or (2,) for (qm1, qm2) (traced).
        damping: DampingParams for a variable damper on the joint (adds the control u3),
            or None for none (a structural choice).
    """

    maccepa: MaccepaParams = MaccepaParams()
    servo_a: float = 20.0
    damping: DampingParams | None = None


class VariableDamping(NamedTuple):
    """A passive joint with a variable damper tau = -b(u3) q' (3.11); control u3 in [0, 1].

    On a ball joint the damper is isotropic: tau = -b(u3) ω (3,), one control.

    Attributes:
        damping: DampingParams (traced).
    """

    damping: DampingParams = DampingParams()


class Torque(NamedTuple):
    """A torque (or, on a slide joint, force) source; control tau in [-limit, limit].

    On a ball joint three controls ``'<joint>.tau_x'``, ``'.tau_y'``, ``'.tau_z'``: the
    torque's components along the joint's local axes (the child body's frame, MuJoCo's
    ball dofs), each in [-limit, limit].

    Attributes:
        limit: the control bound (N m or N), of each component on a ball joint; it sets
            ``MJCFModel.u_min``/``u_max`` only.
    """

    limit: float = 1.0


ActuatorSpec = MaccepaServo | VariableDamping | Torque

# Control bounds and names per actuator kind (the one-link MACCEPA-VD's bounds).
_MACCEPA_BOUNDS = ((-np.pi / 2, np.pi / 2), (0.0, np.pi / 2))
_DAMPING_BOUNDS = (0.0, 1.0)


class MJCFParams(NamedTuple):
    """The traced parameters of an :class:`MJCFModel`.

    Attributes:
        body_mass: (nbody,) masses (kg), index 0 the world body (unused).
        body_inertia: (nbody, 3) principal inertias about the COM (kg m^2).
        actuators: dict joint name -> its actuator spec (MaccepaServo, VariableDamping,
            Torque) holding that joint's actuator parameters.
    """

    body_mass: Array
    body_inertia: Array
    actuators: dict


class MJCFModel(NamedTuple):
    """What :func:`from_mjcf` returns: everything a :class:`vsa_jax.Phase` needs.

    Attributes:
        dynamics: ``f(x, u, params: MJCFParams) -> x'`` (state_dim,), the time derivative of
            x (for a quaternion its rate q ⊗ (0, ω) / 2).
        state_dim, control_dim: nq + nv + 4 k and the number of controls.
        integrator: SemiImplicitEuler over the joint and motor (position, velocity) pairs,
            with the ball and free joints' quaternions in ``quaternion_index``.
        params: the default MJCFParams (from the file and the actuator specs).
        u_min, u_max: (control_dim,) control bounds.
        state_names, control_names: labels of the state and control entries.
        joint_names: the model's joints in qpos order.
        body_names: the model's bodies (index 0 the world), matching ``body_mass``.
        nq: the number of joint coordinates (qpos entries).
        mj_model: the MuJoCo ``MjModel`` (for rendering or MuJoCo's own tools).
        nv: the number of joint velocities (qvel entries; nq = nv without ball and free
            joints).
    """

    dynamics: Callable
    state_dim: int
    control_dim: int
    integrator: SemiImplicitEuler
    params: MJCFParams
    u_min: np.ndarray
    u_max: np.ndarray
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    body_names: tuple[str, ...]
    nq: int
    mj_model: object
    nv: int

    def state(self, qpos: ArrayLike, qvel: ArrayLike | None = None) -> Array:
        """A state (state_dim,) at joint positions ``qpos`` (nq,), velocities ``qvel``
        (nv,; zero if None), every MACCEPA motor at rest with qm1 = the joint angle
        (clipped to the u1 bounds) and qm2 = 0. Quaternions are taken as given (MJX
        normalises them before use; the integrator's first step returns them normalised).

        Raises:
            ValueError: ``qpos`` or ``qvel`` of another shape.
        """
        qpos = jnp.asarray(qpos, dtype=jnp.float64)
        qvel = jnp.zeros(self.nv) if qvel is None else jnp.asarray(qvel, dtype=jnp.float64)
        for name, value, size, labels in (("qpos", qpos, self.nq, self.state_names[:self.nq]),
                                          ("qvel", qvel, self.nv, self.state_names[self.nq:self.nq + self.nv])):
            if value.shape != (size,):
                raise ValueError(f"MJCFModel.state: {name} must have shape ({size},) ({', '.join(labels)}), "
                                 f"got shape {value.shape}")
        address = np.asarray(self.mj_model.jnt_qposadr)
        joints = [int(address[i]) for i, name in enumerate(self.joint_names)
                  if isinstance(self.params.actuators.get(name), MaccepaServo)]
        lo, hi = _MACCEPA_BOUNDS[0]
        qm = [v for i in joints for v in (jnp.clip(qpos[i], lo, hi), jnp.zeros(()))]
        motors = jnp.stack(qm) if qm else jnp.zeros(0)
        return jnp.concatenate([qpos, qvel, motors, jnp.zeros_like(motors)])


def _import_mjx():
    try:
        mujoco = importlib.import_module("mujoco")
        # MJX prints a line when its optional Warp backend is absent; only its JAX backend is used here.
        with contextlib.redirect_stdout(io.StringIO()):
            mjx = importlib.import_module("mujoco.mjx")
    except ImportError as err:
        raise ImportError(f"vsa_jax.models.mjcf needs MuJoCo MJX (Python >= 3.11): {_INSTALL}") from err
    return mujoco, mjx


def _load(mujoco, xml_or_path) -> object:
    """The MjModel of an MJCF string (it contains '<mujoco') or file path."""
    if isinstance(xml_or_path, os.PathLike) or (isinstance(xml_or_path, str) and "<mujoco" not in xml_or_path):
        path = Path(xml_or_path)
        if not path.is_file():
            raise FileNotFoundError(f"from_mjcf: xml_or_path {str(path)!r} is no file (and no MJCF string)")
        try:
            return mujoco.MjModel.from_xml_path(str(path))
        except ValueError as err:
            raise MJCFError(f"from_mjcf: MuJoCo cannot load {str(path)!r}: {err}") from err
    if not isinstance(xml_or_path, str):
        raise ArgumentTypeError(f"from_mjcf: xml_or_path must be an MJCF string or a file path, "
                                f"got {describe(xml_or_path)}")
    try:
        return mujoco.MjModel.from_xml_string(xml_or_path)
    except ValueError as err:
        raise MJCFError(f"from_mjcf: MuJoCo cannot load the MJCF string xml_or_path: {err}") from err


def _names(mujoco, m, obj, count) -> tuple[str, ...]:
    return tuple(mujoco.mj_id2name(m, obj, i) or f"{obj.name.removeprefix('mjOBJ_').lower()}{i}"
                 for i in range(count))


class _Joint(NamedTuple):
    """One joint: its name, type ('hinge', 'slide', 'ball', 'free') and its first qpos
    and qvel (dof) addresses."""

    name: str
    kind: str
    qpos: int
    dof: int


# qpos and qvel sizes per joint type.
_SIZES = {"hinge": (1, 1), "slide": (1, 1), "ball": (4, 3), "free": (7, 6)}


def _joints(mujoco, m, joint_names) -> tuple[_Joint, ...]:
    kinds = [mujoco.mjtJoint(int(t)).name.removeprefix("mjJNT_").lower() for t in m.jnt_type]
    bad = [f"{name!r} ({kind})" for name, kind in zip(joint_names, kinds) if kind not in _SIZES]
    if bad:  # every joint type of MuJoCo 3 and 4 is known; a future one would need its integrator
        raise UnsupportedJointError(f"from_mjcf: hinge, slide, ball and free joints only, the model has "
                                    f"{', '.join(bad)}")
    return tuple(_Joint(name, kind, int(m.jnt_qposadr[i]), int(m.jnt_dofadr[i]))
                 for i, (name, kind) in enumerate(zip(joint_names, kinds)))


def _collision_pairs(mujoco, m) -> list[tuple[int, int]]:
    """Geom pairs MuJoCo's default filter would test for contact (conservative)."""
    flags = int(m.opt.disableflags)
    if flags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT) or flags & int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT):
        return []
    weld, parent = m.body_weldid, m.body_parentid
    filter_parent = not flags & int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    pairs = []
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            bi, bj = weld[m.geom_bodyid[i]], weld[m.geom_bodyid[j]]
            if bi == bj or not (m.geom_contype[i] & m.geom_conaffinity[j] or m.geom_contype[j] & m.geom_conaffinity[i]):
                continue
            related = weld[parent[bi]] == bj or weld[parent[bj]] == bi
            if filter_parent and related and bi != 0 and bj != 0:
                continue
            pairs.append((i, j))
    return pairs


def _check_constraint_free(mujoco, m, joint_names, contacts: bool) -> None:
    """Refuse every constraint but contacts, and contacts too unless ``contacts``."""
    found = [f"joint limits on {joint_names[i]!r}" for i in np.flatnonzero(m.jnt_limited)]
    found += [f"friction loss on joint {joint_names[m.dof_jntid[i]]!r}" for i in np.flatnonzero(m.dof_frictionloss)]
    found += [f"{n} {what}" for n, what in ((m.neq, "equality constraints"), (m.ntendon, "tendons"),
                                             (m.nu, "MuJoCo actuators (remove the <actuator> section)")) if n]
    pairs = [] if contacts else _collision_pairs(mujoco, m)
    if m.npair and not contacts:
        found.append(f"{m.npair} explicit contact pairs (pass contacts=True to keep them)")
    if pairs:
        geoms = _names(mujoco, m, mujoco.mjtObj.mjOBJ_GEOM, m.ngeom)
        found.append(f"{len(pairs)} geom pairs that can collide (e.g. {geoms[pairs[0][0]]!r} and "
                     f"{geoms[pairs[0][1]]!r}; pass contacts=True to keep the contacts, or give display "
                     f"geoms contype=\"0\" conaffinity=\"0\")")
    if found:
        what = "constraint-free models (contacts with contacts=True)" if contacts else \
            "contact- and constraint-free models (contacts with contacts=True)"
        raise MJCFConstraintError(f"from_mjcf: {what} only, the model has {'; '.join(found)}")


def _check_actuators(actuators, joints) -> dict:
    """The specs in joint order."""
    if not isinstance(actuators, Mapping):
        raise ArgumentTypeError(f"from_mjcf: actuators must be a mapping joint name -> MaccepaServo, "
                                f"VariableDamping or Torque, got {describe(actuators)}")
    joint_names = [j.name for j in joints]
    for name, spec in actuators.items():
        if name not in joint_names:
            raise UnknownJointError(f"from_mjcf: actuators[{name!r}]: the model has no joint {name!r} "
                                    f"(joints: {', '.join(joint_names)})")
        if not isinstance(spec, (MaccepaServo, VariableDamping, Torque)):
            raise ArgumentTypeError(f"from_mjcf: actuators[{name!r}] must be a MaccepaServo, VariableDamping "
                                    f"or Torque, got {describe(spec)}")
        kind = joints[joint_names.index(name)].kind
        if kind == "free":
            raise UnsupportedJointError(f"from_mjcf: actuators[{name!r}]: {name!r} is a free joint (a floating "
                                        f"base), which is passive; drive the joints of the bodies below it")
        if isinstance(spec, Torque) and not float(spec.limit) > 0.0:
            raise ValueError(f"from_mjcf: actuators[{name!r}].limit must be > 0, got {spec.limit!r}")
        if isinstance(spec, MaccepaServo):
            if kind != "hinge":
                raise UnsupportedJointError(f"from_mjcf: actuators[{name!r}]: a MaccepaServo drives a hinge "
                                            f"joint, {name!r} is a {kind}")
            if np.shape(spec.servo_a) not in ((), (2,)):
                raise ValueError(f"from_mjcf: actuators[{name!r}].servo_a must be a scalar or (2,), "
                                 f"got shape {np.shape(spec.servo_a)}")
    return {name: (actuators[name]._replace(servo_a=np.asarray(actuators[name].servo_a, dtype=np.float64))
                   if isinstance(actuators[name], MaccepaServo) else actuators[name])
            for name in joint_names if name in actuators}


def _coordinate_names(joint: _Joint) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The names of a joint's qpos and qvel entries."""
    n = joint.name
    rotation = (f"{n}.qw", f"{n}.qx", f"{n}.qy", f"{n}.qz"), (f"{n}.rx'", f"{n}.ry'", f"{n}.rz'")
    if joint.kind == "ball":
        return rotation
    if joint.kind == "free":
        return (f"{n}.x", f"{n}.y", f"{n}.z") + rotation[0], (f"{n}.x'", f"{n}.y'", f"{n}.z'") + rotation[1]
    return (n,), (f"{n}'",)


def _layout(joints, actuators) -> tuple[tuple[str, ...], tuple[str, ...], list, list]:
    """State names, control names and the control bounds (lists of (lo, hi))."""
    motors = [f"{j.name}.qm{i}" for j in joints if isinstance(actuators.get(j.name), MaccepaServo) for i in (1, 2)]
    coordinates = [_coordinate_names(j) for j in joints]
    states = (tuple(n for c in coordinates for n in c[0]) + tuple(n for c in coordinates for n in c[1])
              + tuple(motors) + tuple(f"{m}'" for m in motors))
    controls, bounds = [], []
    for joint in joints:
        name, spec = joint.name, actuators.get(joint.name)
        if isinstance(spec, MaccepaServo):
            controls += [f"{name}.u1", f"{name}.u2"]
            bounds += list(_MACCEPA_BOUNDS)
        if isinstance(spec, VariableDamping) or (isinstance(spec, MaccepaServo) and spec.damping is not None):
            controls.append(f"{name}.u3")
            bounds.append(_DAMPING_BOUNDS)
        if isinstance(spec, Torque):
            axes = (".tau_x", ".tau_y", ".tau_z") if joint.kind == "ball" else (".tau",)
            controls += [name + a for a in axes]
            bounds += [(-float(spec.limit), float(spec.limit))] * len(axes)
    return states, tuple(controls), [b[0] for b in bounds], [b[1] for b in bounds]


def _joint_forces(q, qd, qm, qm_d, u, p: MJCFParams, joints) -> tuple[Array, Array]:
    """Generalised forces (nv,) of the actuators and the motor accelerations (2 k,)."""
    taus, motor_acc = [], []
    c = k = 0  # next control, next MACCEPA joint
    for joint in joints:
        spec = p.actuators.get(joint.name)
        nv = _SIZES[joint.kind][1]
        v = qd[joint.dof] if nv == 1 else qd[joint.dof:joint.dof + nv]
        tau = jnp.zeros(nv)
        if isinstance(spec, MaccepaServo):  # on a hinge
            pair = slice(2 * k, 2 * k + 2)
            tau = maccepa_torque(q[joint.qpos], qm[2 * k], qm[2 * k + 1], spec.maccepa)
            motor_acc.append(servo_acceleration(qm[pair], qm_d[pair], u[c:c + 2], spec.servo_a))
            c, k = c + 2, k + 1
            if spec.damping is not None:
                tau = tau + damping_torque(v, u[c], spec.damping)
                c += 1
        elif isinstance(spec, VariableDamping):
            tau = damping_torque(v, u[c], spec.damping)
            c += 1
        elif isinstance(spec, Torque):
            tau = u[c] if nv == 1 else u[c:c + nv]
            c += nv
        taus.append(jnp.reshape(tau, (nv,)))
    return jnp.concatenate(taus), (jnp.concatenate(motor_acc) if motor_acc else jnp.zeros(0))


def _position_rate(q, qd, joints) -> Array:
    """d qpos / dt (nq,): qvel for hinges and slides, the quaternion rates of ball and free joints."""
    if all(j.kind in ("hinge", "slide") for j in joints):
        return qd
    parts = []
    for j in joints:
        a, d = j.qpos, j.dof
        if j.kind == "ball":
            parts.append(quaternion_rate(q[a:a + 4], qd[d:d + 3]))
        elif j.kind == "free":
            parts += [qd[d:d + 3], quaternion_rate(q[a + 3:a + 7], qd[d + 3:d + 6])]
        else:
            parts.append(qd[d:d + 1])
    return jnp.concatenate(parts)


def _make_dynamics(mjx, mx, data0, joints, nq: int, nv: int, n_motor: int) -> Callable:
    state_dim = nq + nv + 2 * n_motor

    def dynamics(x: ArrayLike, u: ArrayLike, p: MJCFParams) -> Array:
        """x' (state_dim,) of x = (qpos, qvel, qm, qm'), u the controls, p an MJCFParams."""
        if jnp.shape(x) != (state_dim,):
            raise ValueError(f"MJCFModel.dynamics: x must have shape ({state_dim},) = qpos ({nq}), qvel ({nv}) "
                             f"and {2 * n_motor} motor states, got shape {jnp.shape(x)}")
        q, qd = x[:nq], x[nq:nq + nv]
        qm, qm_d = x[nq + nv:nq + nv + n_motor], x[nq + nv + n_motor:]
        tau, qm_dd = _joint_forces(q, qd, qm, qm_d, u, p, joints)
        # MJX mixes bool and float arrays; a caller's strict dtype promotion must not reach it.
        with jax.numpy_dtype_promotion("standard"):
            model = mx.replace(body_mass=p.body_mass, body_inertia=p.body_inertia)
            data = mjx.forward(model, data0.replace(qpos=q, qvel=qd, qfrc_applied=tau))
        return jnp.concatenate([_position_rate(q, qd, joints), data.qacc, qm_d, qm_dd])

    return dynamics


def _integrator(joints, nq: int, nv: int, n_motor: int) -> SemiImplicitEuler:
    """Symplectic Euler over the (position, velocity) pairs, the quaternions on the sphere."""
    positions, velocities, quaternions = [], [], []
    for j in joints:
        if j.kind in ("hinge", "slide"):
            positions.append(j.qpos)
            velocities.append(nq + j.dof)
        elif j.kind == "free":  # position += h v (both in the world frame), then the rotation
            positions += [j.qpos + i for i in range(3)]
            velocities += [nq + j.dof + i for i in range(3)]
            quaternions.append((j.qpos + 3, nq + j.dof + 3))
        else:
            quaternions.append((j.qpos, nq + j.dof))
    positions += [nq + nv + i for i in range(n_motor)]
    velocities += [nq + nv + n_motor + i for i in range(n_motor)]
    return SemiImplicitEuler(position_index=tuple(positions), velocity_index=tuple(velocities),
                             quaternion_index=tuple(quaternions))


def from_mjcf(xml_or_path: str | os.PathLike, actuators: Mapping[str, ActuatorSpec] | None = None,
              contacts: bool = False) -> MJCFModel:
    """Build an :class:`MJCFModel` from an MJCF file path or string (see the module docstring).

    Args:
        xml_or_path: an MJCF document (a str containing ``<mujoco``) or the path of an
            MJCF file (relative mesh and include paths resolve against the file).
        actuators: joint name -> :class:`MaccepaServo` (hinges), :class:`VariableDamping`
            or :class:`Torque` (hinges, slides, ball joints); joints left out, and free
            joints, are passive. None: every joint passive.
        contacts: keep the model's contacts (soft contacts inside a phase, MuJoCo's
            constraint solver). This sets the solver to one iteration
            (``opt.iterations = 1``, also on the returned ``mj_model``): MJX runs more
            iterations in a ``lax.while_loop``, which reverse mode cannot differentiate.
            One Newton iteration with its line search is exact when the constraint rows
            active at the unconstrained acceleration stay active (one foot pressing on
            a plane, as in :data:`LEG2_XML`), an approximation otherwise. The other
            constraints stay refused. False (the default): contacts are refused too.

    Raises:
        ImportError: MuJoCo MJX is not installed (``pip install vsa_jax[mjx]``).
        FileNotFoundError: ``xml_or_path`` is neither a file nor an MJCF string.
        MJCFError: MuJoCo cannot load the model; its subclasses
            UnsupportedJointError (an actuator on a joint it cannot drive: a
            MaccepaServo on a slide or ball joint, any on a free joint),
            UnknownJointError (a name in
            ``actuators`` that is no joint), MJCFConstraintError (contacts without
            ``contacts=True``, limits, equality constraints, tendons, MuJoCo actuators),
            MJCFBackendError (JAX's
            default backend is not the CPU).
        ArgumentTypeError: ``actuators`` is not a mapping of actuator specs.
    """
    mujoco, mjx = _import_mjx()
    if jax.default_backend() != "cpu":
        raise MJCFBackendError(f"from_mjcf: JAX's default backend is {jax.default_backend()!r}; MJCF models run "
                               "in float64 on the CPU only (set JAX_PLATFORMS=cpu)")
    m = _load(mujoco, xml_or_path)
    joint_names = _names(mujoco, m, mujoco.mjtObj.mjOBJ_JOINT, m.njnt)
    joints = _joints(mujoco, m, joint_names)
    contacts = option_bool("from_mjcf: contacts", contacts)
    _check_constraint_free(mujoco, m, joint_names, contacts)
    if contacts:
        m.opt.iterations = 1  # MJX's solver is a while_loop (no reverse mode) for more than one
    specs = _check_actuators({} if actuators is None else actuators, joints)
    nq, nv = int(m.nq), int(m.nv)
    n_motor = 2 * sum(isinstance(s, MaccepaServo) for s in specs.values())
    states, controls, u_min, u_max = _layout(joints, specs)
    # Concrete device arrays even when called while a caller traces (inside a jit, or a
    # model built lazily by a problem function): the model's arrays are constants of the
    # dynamics, and tracers kept in them would leak out of that trace.
    with jax.ensure_compile_time_eval():
        mx = mjx.put_model(m, device=jax.devices("cpu")[0])
        data0 = mjx.make_data(mx)
    dynamics = _make_dynamics(mjx, mx, data0, joints, nq, nv, n_motor)
    params = MJCFParams(body_mass=np.array(m.body_mass, dtype=np.float64),
                        body_inertia=np.array(m.body_inertia, dtype=np.float64), actuators=specs)
    return MJCFModel(dynamics=dynamics, state_dim=nq + nv + 2 * n_motor, control_dim=len(controls),
                     integrator=_integrator(joints, nq, nv, n_motor), params=params,
                     u_min=np.array(u_min, dtype=np.float64), u_max=np.array(u_max, dtype=np.float64),
                     state_names=states, control_names=controls, joint_names=joint_names,
                     body_names=_names(mujoco, m, mujoco.mjtObj.mjOBJ_BODY, m.nbody), nq=nq, mj_model=m, nv=nv)
