"""The compiled world, the default backend: ``backend="numba"``.

The state is the numpy backend's ``(B, N)`` arrays (and, on several lanes, each
vehicle's lane); what differs is that every step of it, on every road (one lane or
several, MOBIL lane changes, a merge lane), runs in the compiled execution of the model
(:mod:`carp_bench.envs.kernel`) instead of a dozen
numpy calls per step. Trajectories and lanes equal the numpy backend's to the bit; sums
over vehicles (metrics, rewards) agree to about 1e-15 relative (they add in another
order), so board protocols, which name ``numpy``, score on the reference.
"""

from __future__ import annotations

from carp_bench.world.numpy_world import NumpyRingWorld

__all__ = ["NumbaRingWorld"]


class NumbaRingWorld(NumpyRingWorld):
    """:class:`NumpyRingWorld` whose holds run compiled (``fused_hold``)."""

    name = "numba"
    #: RingCore.run_hold may run a whole hold in one compiled call on this world's arrays.
    fused_hold = True
    #: The compiled execution simulates every road the numpy world does: several lanes,
    #: MOBIL, a merge lane (carp_bench.envs.kernel).
    max_lanes = None
    supports_merge_lane = True

    def __init__(self, scenario, batch_size: int = 1) -> None:
        from carp_bench.extras import require_backend

        require_backend("numba")  # (a core dependency; missing only from a broken install)
        super().__init__(scenario, batch_size)
