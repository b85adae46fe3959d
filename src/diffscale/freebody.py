r"""The vehicle's MJX physics step with an analytic backward pass.

The vehicle (:func:`diffscale.vehicle.mjcf`) is one free rigid body, its centre of mass at the joint
anchor, principal axes along the body axes, four ``site`` actuators and no contacts, joints limits,
springs or damping. For such a model ``mjx.step`` (Euler integrator) computes exactly

* ``c = clip(ctrl, ctrlrange)``; rotor force ``f = act`` (``filter`` dynamics, ``act' = act + h (c − act)/τ``)
  or ``f = c`` (no dynamics);
* body-frame wrench of the actuators ``F_b = Σ gear[:3] f``, ``τ_b = Σ r × gear[:3] f + gear[3:] f``;
* ``v' = v + h (R F_b + F_ext + m g) / m`` (world-frame linear velocity),
  ``ω' = ω + h I⁻¹ (τ_b − ω × I ω)`` (body-frame angular velocity);
* ``p' = p + h v'``, ``q' = normalize(q ⊗ exp(½ h ω'))``.

MJX gets there through its general pipeline (kinematics, composite inertia, sparse LDL of the 6×6
mass matrix, recursive Newton–Euler, transmission): about 4 300 primitive operations per step, whose
reverse-mode derivative is 7 200 more and stores their intermediates. That backward pass was 80 % of
the gradient's time on CPU. :func:`step_fn` keeps MJX for the forward pass (the simulation is MJX's)
and differentiates the closed form above instead (``jax.custom_vjp``): the same Jacobian to float32
rounding (``tests/test_freebody.py`` checks values and vector-Jacobian products against autodiff
through ``mjx.step``), residuals of 24 floats per step instead of MJX's intermediates.

:func:`from_mjmodel` reads the constants from the compiled ``MjModel`` and refuses a model that is not
such a free body (then use ``physics_grad="mjx"``, plain autodiff through ``mjx.step``).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class FreeBody(NamedTuple):
    """Constants of the free-body step (hashable: tuples and floats)."""
    mass: float
    inertia: tuple          # principal moments, body frame
    dt: float
    gravity: tuple
    site_pos: tuple         # (nu, 3) actuator sites in the body frame
    gear: tuple             # (nu, 6)
    ctrl_lo: tuple
    ctrl_hi: tuple
    tau: tuple              # filter time constants (nu,), () when the actuators have no dynamics


def from_mjmodel(m) -> FreeBody:
    """The free-body constants of ``m`` (a ``mujoco.MjModel``); ``ValueError`` naming the first
    property that makes the closed form inexact."""
    import mujoco
    checks = [
        (m.nbody == 2 and m.njnt == 1 and m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE, "one body with a free joint"),
        (m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER, "the Euler integrator"),
        (bool(m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT) or m.ngeom == 0
         or not np.any(m.geom_contype | m.geom_conaffinity), "no contacts"),
        (m.neq == 0 and m.ntendon == 0 and not np.any(m.jnt_limited), "no equality, tendon or joint limit"),
        (not np.any(m.dof_damping) and not np.any(m.dof_armature) and not np.any(m.jnt_stiffness)
         and not np.any(m.dof_frictionloss), "no damping, armature, stiffness or friction loss"),
        (m.opt.density == 0 and m.opt.viscosity == 0 and not np.any(m.opt.wind), "no fluid forces"),
        (np.allclose(m.body_ipos[1], 0) and np.allclose(m.body_iquat[1], [1, 0, 0, 0]),
         "centre of mass at the joint anchor, principal axes along the body axes"),
        (m.nu > 0 and np.all(m.actuator_trntype == mujoco.mjtTrn.mjTRN_SITE) and np.all(m.actuator_trnid[:, 1] < 0)
         and np.allclose(m.site_quat[m.actuator_trnid[:, 0]], [1, 0, 0, 0]), "actuators on unrotated sites"),
        (np.all(m.site_bodyid[m.actuator_trnid[:, 0]] == 1), "sites on the free body"),
        (np.all(m.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED) and np.allclose(m.actuator_gainprm[:, 0], 1)
         and np.allclose(m.actuator_gainprm[:, 1:], 0) and np.all(m.actuator_biastype == mujoco.mjtBias.mjBIAS_NONE),
         "unit fixed gain, no bias"),
        (np.all(m.actuator_ctrllimited) and not np.any(m.actuator_forcelimited) and not np.any(m.actuator_actlimited),
         "limited controls, unlimited force and activation"),
        (np.all(m.actuator_dyntype == mujoco.mjtDyn.mjDYN_FILTER) and m.na == m.nu
         or np.all(m.actuator_dyntype == mujoco.mjtDyn.mjDYN_NONE) and m.na == 0,
         "all actuators with filter dynamics or all without"),
        (not np.any(m.actuator_actearly), "actearly off"),
    ]
    for ok, what in checks:
        if not ok:
            raise ValueError(f"analytic free-body gradient needs {what}; this model does not have it "
                             f"(use physics_grad='mjx')")
    sid = m.actuator_trnid[:, 0]
    return FreeBody(
        mass=float(m.body_mass[1]), inertia=tuple(float(v) for v in m.body_inertia[1]), dt=float(m.opt.timestep),
        gravity=tuple(float(v) for v in m.opt.gravity),
        site_pos=tuple(tuple(float(v) for v in m.site_pos[i]) for i in sid),
        gear=tuple(tuple(float(v) for v in g) for g in m.actuator_gear),
        ctrl_lo=tuple(float(v) for v in m.actuator_ctrlrange[:, 0]),
        ctrl_hi=tuple(float(v) for v in m.actuator_ctrlrange[:, 1]),
        tau=tuple(float(v) for v in m.actuator_dynprm[:, 0]) if m.na else ())


def _quat_mul(a, b, xp):
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return xp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _rotate(q, v, xp):
    """``R(q) v`` for a unit quaternion ``q = (w, x, y, z)``."""
    u, w = q[1:4], q[0]
    t = 2.0 * xp.cross(u, v)
    return v + w * t + xp.cross(u, t)


def _exp_half(w, h, xp):
    """``exp(½ h ω)`` as a quaternion, smooth at ω = 0 (sin(θ/2)/θ by its series below 1e-3 rad)."""
    th2 = (h * h) * xp.sum(w * w)
    th = xp.sqrt(xp.maximum(th2, 1e-12))
    small = th2 < 1e-6
    sinc = xp.where(small, 0.5 - th2 / 48.0, xp.sin(0.5 * th) / th)      # sin(θ/2)/θ
    cos = xp.where(small, 1.0 - th2 / 8.0, xp.cos(0.5 * th))
    return xp.concatenate([cos[None], (h * sinc) * w])


def step(fb: FreeBody, qpos, qvel, act, ctrl, force_world, xp=None):
    """One Euler step of the free body in closed form: ``(qpos, qvel, act)`` after ``fb.dt``.
    ``force_world``: external force at the centre of mass, world frame (MuJoCo's ``xfrc_applied``)."""
    if xp is None:
        import jax.numpy as xp
    c = xp.clip(ctrl, xp.asarray(np.array(fb.ctrl_lo)), xp.asarray(np.array(fb.ctrl_hi)))
    if fb.tau:
        f = act
        act_new = act + fb.dt * (c - act) / xp.asarray(np.array(fb.tau))
    else:
        f, act_new = c, act
    gear = np.array(fb.gear)
    r = np.array(fb.site_pos)
    f_body = xp.asarray(gear[:, :3].T) @ f
    # Σ r_i × (gear_i f_i) + gear_i[3:] f_i, as a constant 3×nu matrix times f
    arm = np.cross(r, gear[:, :3]) + gear[:, 3:]
    tau_body = xp.asarray(arm.T) @ f
    quat = qpos[3:7]
    qn = quat / xp.sqrt(xp.sum(quat * quat))
    inertia = xp.asarray(np.array(fb.inertia))
    acc = (_rotate(qn, f_body, xp) + force_world) / fb.mass + xp.asarray(np.array(fb.gravity))
    w = qvel[3:6]
    dw = (tau_body - xp.cross(w, inertia * w)) / inertia
    qvel_new = qvel + fb.dt * xp.concatenate([acc, dw])
    pos_new = qpos[0:3] + fb.dt * qvel_new[0:3]
    q = _quat_mul(quat, _exp_half(qvel_new[3:6], fb.dt, xp), xp)
    q = q / xp.sqrt(xp.sum(q * q))
    return xp.concatenate([pos_new, q]), qvel_new, act_new


def step_fn(mx, template, fb: FreeBody | None):
    """``f(qpos, qvel, act, ctrl, force_world) -> (qpos, qvel, act)``: one ``mjx.step`` of model ``mx``
    (``template``: an ``mjx.Data`` to fill). With ``fb`` its reverse-mode derivative is that of
    :func:`step` (analytic); with ``None`` plain autodiff through MJX."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    def mjx_step(qpos, qvel, act, ctrl, force_world):
        xfrc = jnp.zeros((mx.nbody, 6), qpos.dtype).at[1, 0:3].set(force_world)
        d = mjx.step(mx, template.replace(qpos=qpos, qvel=qvel, act=act, ctrl=ctrl, xfrc_applied=xfrc))
        return d.qpos, d.qvel, d.act

    if fb is None:
        return mjx_step
    f = jax.custom_vjp(mjx_step)

    def fwd(*args):
        return mjx_step(*args), args

    def bwd(args, ct):
        return jax.vjp(lambda *a: step(fb, *a, xp=jnp), *args)[1](ct)

    f.defvjp(fwd, bwd)
    return f
