"""The batched rollout compiles once: later calls with the same shapes (other episodes, other law
parameters, a batch that pads to the same chunk shape) reuse the executable."""
import dataclasses

import jax
import numpy as np

from diffscale import rollout, scenarios
from diffscale.config import LawConfig, ScenarioConfig


def test_second_call_does_not_recompile():
    sc = ScenarioConfig(duration_s=1.0)
    law = LawConfig(alpha=10.0)
    env = rollout.make_env(sc, law)
    lp = rollout.law_params(law)
    fn = rollout._batched_fn(env, tuple(rollout._law_axes(lp)), False, tuple(jax.local_devices()))
    before = fn._cache_size()
    rollout.run_batch(env, scenarios.sample(sc, 0, 10), law)
    after_first = fn._cache_size()
    assert after_first == before + 1
    rollout.run_batch(env, scenarios.sample(sc, 1, 10), LawConfig(alpha=12.0, d_thr=2.0))   # new values
    rollout.run_batch(env, scenarios.sample(sc, 2, 13), law)                                # same padded shape
    rollout.run_batch(env, scenarios.sample(sc, 3, 40), law, chunk_size=16)                 # chunks of 16
    assert fn._cache_size() == after_first


def test_episode_sampling_compiles_once_per_distribution_whatever_the_size():
    """scenarios.sample reuses one compiled draw per distribution, for every batch size (it draws in blocks of
    SAMPLE_BLOCK): the tuning job draws a fresh block of episodes per CMA-ES generation / gradient iteration, and
    asks for a handful of sizes (training, validation, test, calibration); a compile per draw or per size was host
    and compile time."""
    sc = ScenarioConfig(duration_s=1.0)
    first = scenarios.sample(sc, 0, 10, start=0)
    fn = scenarios._sampler(scenarios.draw_structure(sc))
    n = fn._cache_size()
    big = scenarios.SAMPLE_BLOCK + 37
    for seed, start, size in ((0, 10, 10), (5, 0, 3), (7, 12345, 10), (0, 0, big)):
        scenarios.sample(sc, seed, size, start=start)
    assert fn._cache_size() == n
    # and the stream itself is unchanged: episode i depends only on (seed, i), whatever the block
    again = scenarios.sample(ScenarioConfig(duration_s=1.0), 0, 4, start=6)
    assert (jax.numpy.asarray(again.scale) == first.scale[6:10]).all()
    across = scenarios.sample(sc, 0, big)           # two blocks, the second cut: the same episodes as one by one
    assert across.scale.shape == (big,)
    tail = scenarios.sample(sc, 0, 5, start=big - 5)
    assert (across.scale[-5:] == tail.scale).all() and (across.delay_steps[:10] == first.delay_steps).all()


def test_a_smaller_batch_runs_in_a_compiled_shape_that_holds_it():
    """run_batch pads a batch into a shape its program already has when that at most doubles it (the α_0(N) table's
    252 fine probes run in the 504 coarse probes' program: one compile less); the padding copies change nothing."""
    sc = ScenarioConfig(duration_s=1.0)
    law = LawConfig(alpha=11.0)
    env = rollout.make_env(sc, law)
    lp = rollout.law_params(law)
    fn = rollout._batched_fn(env, tuple(rollout._law_axes(lp)), False, tuple(jax.local_devices()))
    big = rollout.run_batch(env, scenarios.sample(sc, 4, 40), law)          # 48 episodes a call
    n = fn._cache_size()
    small = rollout.run_batch(env, scenarios.sample(sc, 4, 20), law)        # 32 would be a new shape; 48 holds it
    assert fn._cache_size() == n
    for k, v in small.items():
        assert v.shape[0] == 20
        np.testing.assert_array_equal(v, big[k][:20], err_msg=k)
    rollout.run_batch(env, scenarios.sample(sc, 4, 8), law)                 # 16: 48 would triple it, a new shape
    assert fn._cache_size() == n + 1


def test_distributions_that_differ_only_in_their_ranges_share_one_draw():
    """The draw takes the distribution's ranges and levels as arguments (scenarios.DRAW_NUMBERS): the tuning job's
    wide-delay comparison and noise tail draw with its envelope's program, and each gets its own numbers."""
    sc = ScenarioConfig(duration_s=1.0, vo_noise_factor=(1.0, 2.0))
    scenarios.sample(sc, 0, 10)
    fn = scenarios._sampler(scenarios.draw_structure(sc))
    n = fn._cache_size()
    other = dataclasses.replace(sc, delay_steps=(7, 9), scale=(2.0, 3.0), vo_noise_factor=(3.0, 3.0), gust_mps=0.4)
    assert scenarios.draw_structure(other) == scenarios.draw_structure(sc)
    ep = scenarios.sample(other, 0, 200)
    assert fn._cache_size() == n
    d, s = np.asarray(ep.delay_steps), np.asarray(ep.scale)
    assert d.min() == 7 and d.max() == 9 and s.min() >= 2.0 and s.max() <= 3.0
    assert np.all(np.asarray(ep.gust_mps) == np.float32(0.4))
    plain = scenarios.sample(dataclasses.replace(other, vo_noise_factor=(1.0, 1.0)), 0, 200)   # the same stream
    np.testing.assert_allclose(np.asarray(ep.vel_sigma_mps), 3.0 * np.asarray(plain.vel_sigma_mps), rtol=1e-5)
    # a distribution without a noise factor draws none: another structure
    assert scenarios.draw_structure(ScenarioConfig(duration_s=1.0)) != scenarios.draw_structure(sc)
