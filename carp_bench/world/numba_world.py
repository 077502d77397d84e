"""The numpy world with a compiled hold: ``backend="numba"`` (needs ``pip install numba``).

The state is the numpy backend's ``(B, N)`` float64 arrays; what differs is that
:meth:`RingCore.run_hold <carp_bench.envs.core.RingCore.run_hold>` runs each hold in one
compiled call (:mod:`carp_bench.envs.kernel`) instead of a dozen numpy calls per step, which
is what costs time at small batches. Per-step calls (the PettingZoo view, the warm-up)
take the numpy path on the same arrays. Trajectories equal the numpy backend's; metrics
agree to about 1e-15 relative (sums over vehicles add in another order), so results
made with it are not the numpy backend's to the bit, and it is not the default.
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
    #: MOBIL, a merge lane (carp_bench.envs.kernel_lanes).
    max_lanes = None
    supports_merge_lane = True

    def __init__(self, scenario, batch_size: int = 1) -> None:
        try:
            import numba  # noqa: F401
        except ImportError as exc:
            raise ImportError("backend='numba' needs numba: pip install numba "
                              "(or carp-bench[fast])") from exc
        super().__init__(scenario, batch_size)
