"""The closed-form free-body step (the physics' backward pass) against MJX: values, Jacobians,
vector-Jacobian products, and the models it must refuse."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffscale import freebody, rollout, scenarios, tune
from diffscale.config import LawConfig, ScenarioConfig
from diffscale.surrogate import SurrogateLaw
from diffscale.vehicle import mjcf


def _states(n, seed=0):
    """Random states far from hover: tilted, spinning, motors saturating, strong external force."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = rng.normal(size=4)
        yield (np.r_[rng.normal(size=3), q / np.linalg.norm(q)], rng.normal(size=6) * 3.0,
               rng.uniform(0.0, 2.5, 4), rng.uniform(-0.5, 3.0, 4), rng.normal(size=3))


def _env(**veh):
    sc = ScenarioConfig(duration_s=1.0)
    v = dataclasses.replace(sc.vehicle_config(), **veh)
    return rollout.materialize(rollout.make_env(sc, LawConfig(alpha=10.0), vehicle=v))


@pytest.mark.parametrize("veh", [{}, {"motor_tau_s": 0.0}], ids=["motor-lag", "ideal-motors"])
def test_closed_form_matches_mjx_step_and_its_jacobian(veh):
    env = _env(**veh)
    fb = freebody.from_mjmodel(env.mj)
    mjx_step = jax.jit(freebody.step_fn(env.mx, env.template, None))
    cat = lambda f: (lambda *a: jnp.concatenate(f(*a)))
    jac_mjx = jax.jit(jax.jacobian(cat(mjx_step), argnums=range(5)))
    jac_fb = jax.jit(jax.jacobian(cat(lambda *a: freebody.step(fb, *a)), argnums=range(5)))
    for qpos, qvel, act, ctrl, force in _states(6):
        act = act[: env.mj.na]
        args = [jnp.asarray(x, jnp.float32) for x in (qpos, qvel, act, ctrl, force)]
        for a, b in zip(mjx_step(*args), freebody.step(fb, *args)):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=2e-6)
        for a, b in zip(jac_mjx(*args), jac_fb(*args)):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)


def test_custom_vjp_forward_is_mjx_and_backward_is_the_closed_form():
    env = _env()
    fb = freebody.from_mjmodel(env.mj)

    def value_and_vjp(f):
        def g(args, ct):
            out, vjp = jax.vjp(f, *args)
            return out, vjp(ct)
        return jax.jit(g)
    f_an = value_and_vjp(freebody.step_fn(env.mx, env.template, fb))
    f_mjx = value_and_vjp(freebody.step_fn(env.mx, env.template, None))
    rng = np.random.default_rng(3)
    for qpos, qvel, act, ctrl, force in _states(4, seed=1):
        args = tuple(jnp.asarray(x, jnp.float32) for x in (qpos, qvel, act, ctrl, force))
        ct = tuple(jnp.asarray(rng.normal(size=n), jnp.float32) for n in (7, 6, 4))
        (out_an, g_an), (out_mjx, g_mjx) = f_an(args, ct), f_mjx(args, ct)
        for a, b in zip(out_an, out_mjx):
            np.testing.assert_array_equal(a, b)                    # the forward pass is mjx.step itself
        for a, b in zip(g_an, g_mjx):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_tuning_gradient_same_with_either_physics_backward():
    sc = ScenarioConfig(duration_s=1.5)
    law = LawConfig(alpha=10.0)
    tc = tune.TuneConfig()
    space = tune.make_space(sc, law, tc)
    ep = scenarios.sample(sc, 5, 8)
    theta = jnp.asarray(space.theta0(law), jnp.float32)
    grads = {}
    for mode in ("analytic", "mjx"):
        env = rollout.materialize(rollout.make_env(sc, law, law_impl=SurrogateLaw("soft", 0.3), physics_grad=mode))
        f = tune.soft_objective_fn(env, space, tc.weights, sc.duration_s, remat_ticks=50)
        (j, _), g = jax.jit(jax.value_and_grad(f, has_aux=True))(theta, ep, 0.3)
        grads[mode] = (float(j), np.asarray(g))
    assert grads["analytic"][0] == grads["mjx"][0]
    g_a, g_m = grads["analytic"][1], grads["mjx"][1]
    assert np.all(np.isfinite(g_a)) and np.linalg.norm(g_m) > 0
    np.testing.assert_allclose(g_a, g_m, rtol=1e-3, atol=1e-4 * np.max(np.abs(g_m)))


@pytest.mark.parametrize("edit, what", [
    (lambda x: x, None),                                         # the vehicle itself
    (lambda x: x.replace('contact="disable" ', ""), None),     # its box geom has contype 0: still no contacts
    (lambda x: x.replace('<inertial pos="0 0 0"', '<inertial pos="0.01 0 0"'), "centre of mass"),
    (lambda x: x.replace("    </body>\n  </worldbody>", '<body name="arm"><joint type="hinge"/><inertial pos="0 0 0" '
                         'mass="0.01" diaginertia="1e-5 1e-5 1e-5"/></body></body></worldbody>'),
     "one body with a free joint"),
    (lambda x: x.replace('integrator="Euler"', 'integrator="RK4"'), "Euler"),
    (lambda x: x.replace("<option ", '<option density="1.2" '), "fluid"),
    (lambda x: x.replace('ctrllimited="true"', 'ctrllimited="true" forcelimited="true" forcerange="0 1"', 1),
     "unlimited force"),
])
def test_models_the_closed_form_does_not_cover_are_refused(edit, what):
    import mujoco
    m = mujoco.MjModel.from_xml_string(edit(mjcf(ScenarioConfig().vehicle_config())))
    if what is None:
        freebody.from_mjmodel(m)
        return
    with pytest.raises(ValueError, match=what):
        freebody.from_mjmodel(m)


def test_unknown_physics_grad_is_refused_naming_it():
    with pytest.raises(ValueError, match="physics_grad = 'finite-differences'"):
        rollout.make_env(ScenarioConfig(), physics_grad="finite-differences")
