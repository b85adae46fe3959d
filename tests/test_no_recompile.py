"""The batched rollout compiles once: later calls with the same shapes (other episodes, other law
parameters, a batch that pads to the same chunk shape) reuse the executable."""
import jax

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
    fn = scenarios._sampler(sc)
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
