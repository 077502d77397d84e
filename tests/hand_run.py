"""An episode loop written out by hand, independent of carp_bench.runner, for tests that
check the runner's (and the harnesses') numbers against it."""

import numpy as np


def play(policy, core):
    """Run every ring of ``core`` (already reset) to its end, ``policy`` advising every
    advised vehicle at every hold, advice clipped to [0, A_max] as SPEC section 3 says."""
    B, k = core.batch_size, core.num_advised
    policy.reset(B * k)
    while not core.done.all():
        obs = core.observation(policy.observe_traits)
        advice = np.asarray(policy.advise(obs.reshape(B * k, -1).astype(np.float32)), dtype=float)
        core.run_hold(np.clip(advice.reshape(B, k), 0.0, core.scenario.max_advice_mps), ~core.done)
