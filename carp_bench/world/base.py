"""The simulation interface: kinematics of a batch of rings (one lane, or several).

A backend owns positions and speeds of ``batch_size`` independent rings of
``num_vehicles`` vehicles each and nothing else. Behaviour (IDM humans, the simulated
driver, the safety rule) lives in :mod:`carp_bench.behaviour` and is computed above the
backend from the state the backend reports, so every backend simulates the same traffic.

Conventions, shared by every backend:

* Vehicle ``i`` of a ring follows vehicle ``(i + 1) % num_vehicles``; vehicles are
  indexed in driving order and never overtake (single lane).
* ``positions_m`` are front-bumper positions along the lane, in ``[0, ring_length_m)``.
* ``gaps_m[b, i]`` is the bumper-to-bumper gap from vehicle ``i`` to its leader:
  ``(x[i+1] - x[i]) mod L - vehicle_length``. A gap ``<= 0`` is a collision.
* One :meth:`RingSimulation.step` is one simulation step of ``step_s`` seconds with
  SUMO's default semi-implicit Euler update: the caller supplies the speeds ``v'`` the
  vehicles will have at the end of the step (already ``>= 0``), and the backend moves
  them ``x' = x + v' * step_s``.

Several lanes (``scenario.num_lanes > 1``, a backend whose ``max_lanes`` allows it): the
lanes share the longitudinal coordinate; the backend also keeps each vehicle's lane
(:attr:`RingSimulation.lanes`), decides the humans' lane changes in :meth:`step` with its
own lane-change model, and takes ``reset(..., lanes=, lane_keeping=)``. Indices no
longer follow driving order; ``gaps_m`` and ``leader_speeds_mps`` are to the leader in
the vehicle's lane (:mod:`carp_bench.behaviour.lanes`).

Capabilities. A backend declares what it can do as class attributes, read without
building a world through :func:`carp_bench.world.backend_class`; code above the world
consults these, never a backend's name:

* ``max_batch_size`` - the most rings one world can hold (``None``: no limit);
* ``supports_gui`` - whether ``gui=True`` (``render_mode="human"``) shows the ring live;
* ``max_lanes`` - the most lanes a scenario may have on it (``None``: no limit);
* ``supports_merge_lane`` - whether it simulates a merge lane (``Scenario.merge_lane_m``);
* ``measures_emissions`` - whether :meth:`RingSimulation.extra_metrics` gives each
  vehicle's ``fuel_mg`` and ``co2_mg`` of the last step [mg];
* ``frame_shape`` - the ``(height, width, 3)`` of the backend's own picture of a ring
  (:meth:`RingSimulation.render_frame`, the views' ``rgb_array``); ``None``: it draws none,
  and the views draw :func:`carp_bench.envs.render.ring_frame` instead.
"""

from __future__ import annotations

import abc

import numpy as np

from carp_bench.scenarios import Scenario
from carp_bench.validation import positive_int
from carp_bench.behaviour.lanes import lane_gaps, lane_leaders

__all__ = ["RingSimulation", "ring_gaps", "SimulationError"]


class SimulationError(RuntimeError):
    """The simulator failed (e.g. SUMO raised, a vehicle teleported or left the network,
    or a commanded speed was not applied). The episode cannot go on; reset the world."""


def ring_gaps(positions_m: np.ndarray, ring_length_m: float, vehicle_length_m: float) -> np.ndarray:
    """Bumper-to-bumper gap of every vehicle to its leader, shape like ``positions_m``."""
    x = np.asarray(positions_m, dtype=float)
    gaps = np.empty_like(x)
    np.subtract(x[..., 1:], x[..., :-1], out=gaps[..., :-1])
    np.subtract(x[..., :1], x[..., -1:], out=gaps[..., -1:])
    np.mod(gaps, ring_length_m, out=gaps)
    gaps -= vehicle_length_m
    return gaps


class RingSimulation(abc.ABC):
    """A batch of ``batch_size`` independent rings of one scenario."""

    #: Name used by ``backend=...`` to select this implementation.
    name: str = "abstract"
    #: The most rings one world can hold; ``None``: no limit.
    max_batch_size: int | None = None
    #: The most lanes a scenario on this backend may have; ``None``: no limit.
    max_lanes: int | None = 1
    #: Whether a scenario's merge lane (``merge_lane_m``, ``ramp_share``) is simulated.
    supports_merge_lane: bool = False
    #: Whether the constructor takes ``gui=True`` and shows the ring live.
    supports_gui: bool = False
    #: Whether :meth:`extra_metrics` gives per-vehicle ``fuel_mg`` and ``co2_mg``.
    measures_emissions: bool = False
    #: Whether RingCore may run a whole hold in one compiled call on ``_x`` / ``_v``
    #: (:mod:`carp_bench.envs.kernel`); the world's arrays must be numpy float64.
    fused_hold: bool = False
    #: Why ``max_batch_size`` is what it is, and what to do instead (error messages).
    batch_limit_note: str = ""
    #: ``(height, width, 3)`` of :meth:`render_frame`'s pictures; ``None``: no picture of
    #: its own (the views draw :func:`carp_bench.envs.render.ring_frame`).
    frame_shape: tuple[int, int, int] | None = None

    @classmethod
    def simulates(cls, scenario: Scenario) -> bool:
        """Whether this backend can simulate ``scenario``'s road (lanes, merge lane)."""
        lanes_ok = cls.max_lanes is None or scenario.num_lanes <= cls.max_lanes
        return lanes_ok and (scenario.merge_lane_m is None or cls.supports_merge_lane)

    def __init__(self, scenario: Scenario, batch_size: int = 1) -> None:
        batch_size = positive_int(batch_size, "batch_size")
        if self.max_batch_size is not None and batch_size > self.max_batch_size:
            raise ValueError(f"batch_size={batch_size!r} is invalid for backend={self.name!r}; "
                             f"allowed: an int in [1, {self.max_batch_size}]"
                             + (f" ({self.batch_limit_note})" if self.batch_limit_note else ""))
        if not type(self).simulates(scenario):
            raise ValueError(f"backend={self.name!r} is invalid for scenario {scenario.id!r} "
                             f"(num_lanes={scenario.num_lanes}, merge lane "
                             f"{scenario.merge_lane_m}); this backend simulates "
                             f"num_lanes <= {self.max_lanes}"
                             + ("" if self.supports_merge_lane else " and no merge lane"))
        self.scenario = scenario
        self.batch_size = int(batch_size)
        self.num_vehicles = scenario.num_vehicles
        self.multilane = scenario.num_lanes > 1

    @abc.abstractmethod
    def reset(self, rings: np.ndarray, positions_m: np.ndarray, speeds_mps: np.ndarray) -> None:
        """Place the vehicles of the rings with indices ``rings`` (shape ``(R,)``).

        ``positions_m`` and ``speeds_mps`` have shape ``(R, num_vehicles)``.
        """

    @abc.abstractmethod
    def step(self, next_speeds_mps: np.ndarray, active: np.ndarray | None = None) -> None:
        """Advance one step with end-of-step speeds ``next_speeds_mps`` ``(B, N)``.

        ``active`` is an optional boolean mask ``(B,)``; inactive rings do not move.
        """

    def render_frame(self, b: int, advised, advice_mps) -> np.ndarray:
        """The backend's own picture of ring ``b`` (only where ``frame_shape`` is set),
        ``frame_shape`` ``uint8`` RGB; with ``gui=True`` it is also shown in the window.

        The world knows no advice, so the caller says what to mark: ``advised``, the
        indices of the advised vehicles ``(k,)``, and ``advice_mps``, the advice in force
        for each ``(k,)`` [m/s] (NaN: none).
        """
        raise NotImplementedError(f"backend={self.name!r} draws no picture of its own "
                                  "(frame_shape is None)")

    # Backends keep the state in these two (B, N) arrays, updated in place (and, on
    # several lanes, each vehicle's lane in the int array _lane).
    _x: np.ndarray
    _v: np.ndarray
    _lane: np.ndarray | None = None

    @property
    def positions_m(self) -> np.ndarray:
        """Front-bumper positions ``(B, N)`` in ``[0, ring_length_m)`` [m]."""
        return self._x

    @property
    def speeds_mps(self) -> np.ndarray:
        """Speeds ``(B, N)`` [m/s]."""
        return self._v

    @property
    def lanes(self) -> np.ndarray:
        """Lane of each vehicle ``(B, N)`` (int, 0 = the first lane; all 0 on one lane)."""
        if self._lane is None:
            self._lane = np.zeros((self.batch_size, self.num_vehicles), dtype=np.intp)
        return self._lane

    # Derived arrays are computed once per state; subclasses call _state_changed().
    _derived: dict | None = None

    def _state_changed(self) -> None:
        self._derived = None

    def state_changed(self, **known: np.ndarray) -> None:
        """The state was changed in place from outside (the compiled execution writes
        :meth:`kernel_arrays`): forget what was derived from it, and take ``known``
        (name -> array: ``gaps``, ``advisor_obs``) as derived from the new state. On
        several lanes ``gaps`` is left out: there the gaps are derived with their leaders
        (:meth:`_lane_leaders`), and are computed again when asked for."""
        if self.multilane:
            known.pop("gaps", None)
        self._derived = known or None

    def derived(self, name: str, compute):
        """``compute()``, computed once per state and kept under ``name`` (read-only
        arrays that several readers share, such as the advisors' observation)."""
        return self._cached(name, compute)

    def _cached(self, name: str, compute):
        if self._derived is None:
            self._derived = {}
        value = self._derived.get(name)
        if value is None:
            value = self._derived[name] = compute()
        return value

    @property
    def gaps_m(self) -> np.ndarray:
        """Bumper-to-bumper gaps to the leader ``(B, N)`` [m] (read-only)."""
        if self.multilane:
            return self._lane_leaders()[1]
        return self._cached("gaps", lambda: ring_gaps(
            self.positions_m, self.scenario.ring_length_m, self.scenario.vehicle_length_m))

    @property
    def leader_speeds_mps(self) -> np.ndarray:
        """Speed of each vehicle's leader ``(B, N)`` [m/s] (read-only; 0 where the end of
        a merge lane is ahead)."""
        if self.multilane:
            return self._cached("leader", self._lane_leader_speeds)
        return self._cached("leader", lambda: np.concatenate(
            (self.speeds_mps[..., 1:], self.speeds_mps[..., :1]), axis=-1))

    def _lane_leaders(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(leader, gap_m, at_lane_end)`` in each vehicle's lane, once per state."""
        return self._cached("lane_leaders", lambda: lane_gaps(
            self.positions_m, self.lanes, self.scenario, self._in_lane()))

    def _in_lane(self) -> tuple[np.ndarray, np.ndarray]:
        """``(leader, distance_m)`` of :func:`~carp_bench.behaviour.lanes.lane_leaders`: the
        nearest vehicle ahead in the same lane (no yielding), once per state."""
        return self._cached("in_lane", lambda: lane_leaders(
            self.positions_m, self.lanes, self.scenario.ring_length_m))

    def _lane_leader_speeds(self) -> np.ndarray:
        leader, _, at_end = self._lane_leaders()
        v = self.speeds_mps
        # (one ring: a plain gather, the same values without take_along_axis's set-up)
        speeds = v[0][leader] if v.shape[0] == 1 else np.take_along_axis(v, leader, axis=1)
        speeds[at_end] = 0.0
        return speeds

    def collisions(self) -> np.ndarray:
        """Boolean ``(B,)``: does any vehicle of the ring overlap its leader?"""
        return self._cached("collisions", lambda: (self.gaps_m <= 0.0).any(axis=-1))

    def extra_metrics(self) -> dict[str, np.ndarray]:
        """Backend-specific per-step measurements (e.g. fuel from SUMO); none here."""
        return {}

    def close(self) -> None:
        """Release backend resources. Safe to call twice."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
