"""A reference backend on highway-env: its road, its vehicles and its MOBIL lane changes.

``backend="highway"`` moves the rings' vehicles the way every backend does (the caller
gives the end-of-step speeds; ``x' = x + v' * step_s``) and leaves the humans' lane
changes to highway-env (``highway_env.vehicle.behavior.IDMVehicle.change_lane_policy``
and ``mobil``) instead of :func:`carp_bench.behaviour.lanes.mobil_lane_changes`, so a result
on a multi-lane scenario can be checked against an independent lane-change
implementation.

Road. Each ring is one highway-env ``Road`` on a ``RoadNetwork`` of ``num_lanes``
``StraightLane`` s from ``(0, 4 k)`` to ``(ring_length_m, 4 k)`` (lane ``k``, 4 m wide,
no speed limit). highway-env has no periodic road, so the road is made periodic here:

* a vehicle's highway-env longitudinal position is the shared coordinate ``x`` of
  :attr:`positions_m` (front bumper, wrapped into ``[0, ring_length_m)`` after every
  move; the same offset for every vehicle, so distances between vehicles are unchanged);
* the road's ``neighbour_vehicles`` (the neighbour search MOBIL calls) looks round the
  ring: the vehicle ahead (behind) in a lane is the nearest one forward (backward) modulo
  ``ring_length_m`` among the vehicles whose *reported* lane (below) is that lane;
* a vehicle's ``lane_distance_to`` (the distance highway-env's IDM reads) is the
  bumper-to-bumper gap forward round the ring, ``(x_other - x) mod L - vehicle_length``.

IDM inside MOBIL. highway-env's ``IDMVehicle.acceleration`` is the IDM
``a (1 - (v / v0)^delta - (d* / d)^2)``, ``d* = DISTANCE_WANTED + v T + v dv / (2 sqrt(a b))``
with ``d`` from ``lane_distance_to``; with ``d`` the bumper gap as above and the class
attributes mapped from the scenario (``COMFORT_ACC_MAX = a``, ``COMFORT_ACC_MIN = -b``,
``TIME_WANTED = T``, ``DELTA = delta``, ``DISTANCE_WANTED = s0``, ``target_speed = v0``)
it is the scenario's IDM (:mod:`carp_bench.behaviour.idm`) except that highway-env does
not clip the dynamic part of ``d*`` at 0. With highway-env's own values (``d`` centre to
centre, ``DISTANCE_WANTED = 5 m + length``, a = 3, b = 5, T = 1.5 s) its MOBIL would
weigh accelerations the simulated humans never have. MOBIL's parameters come from
:class:`~carp_bench.scenarios.LaneChangeParams`: ``POLITENESS``,
``LANE_CHANGE_MIN_ACC_GAIN``, ``LANE_CHANGE_MAX_BRAKING_IMPOSED``, ``LANE_CHANGE_DELAY =
decision_interval_s``.

Decisions are highway-env's, unchanged: each human's timer (started at highway-env's
``(x + y) pi mod LANE_CHANGE_DELAY``, so staggered and deterministic) fires once per
``LANE_CHANGE_DELAY``; it then tries the lane to its right and to its left in turn and
takes the last one MOBIL accepts (not the better of the two); a vehicle below 1 m/s never
starts a change; while a change is under way the vehicle takes no new decision, and
aborts it when another vehicle changing into the same lane is less than its desired gap
ahead. The humans decide one after another in index order, each on the state left by
those before it (highway-env's ``Road.act``). The vehicles of reset's ``lane_keeping``
(version 0's advised vehicles) are built with ``enable_lane_change=False``; the others,
version 1's advised vehicles among them, decide by the same MOBIL as the humans.

Reported lane. A change is continuous in highway-env: the vehicle steers over with
highway-env's lateral controller (``ControlledVehicle.steering_control`` and the
bicycle model of ``Vehicle.step``, at the vehicle's speed; the longitudinal position is
then set back to the shared coordinate). :attr:`lanes` reports the *target* lane from
the step MOBIL takes it (as the numpy world changes lanes at once), so the caller's
leaders and MOBIL's safety check are about the same lane; the steering only decides when
the vehicle may decide again. A change (or an abort back) that would put the vehicle
onto or under another vehicle of its new lane in the shared coordinate is undone
(:func:`carp_bench.behaviour.lanes` does the same). :attr:`lane_changes` counts the changes
of the reported lane since each ring's reset (an abort counts as a change back).

Nothing here draws a random number: one state gives one next state.

Pictures. :meth:`HighwayRingWorld.render_frame` draws a ring with highway-env's renderer
(:mod:`carp_bench.world.highway_graphics`: its road and vehicle graphics, pygame, offscreen),
``(150, 600, 3)``, following the first advised vehicle, the advised vehicles green, the
advice in force written at the top; that is the views' ``rgb_array`` on this backend. With
``gui=True`` (``render_mode="human"``) the constructor opens a pygame window and every
:meth:`render_frame` of ring 0 is shown in it; :meth:`close` closes it. pygame needs a
display for the window (``$DISPLAY``, or ``SDL_VIDEODRIVER=dummy`` to draw into none).
"""

from __future__ import annotations

import numpy as np

from carp_bench.scenarios import Scenario
from carp_bench.world.base import RingSimulation
from carp_bench.behaviour.lanes import undo_overlaps

__all__ = ["HighwayRingWorld"]

#: highway-env's default lane width [m].
LANE_WIDTH_M = 4.0
_SETTLED_M = 1e-3  # closer than this to the lane centre, with no heading: done steering


def _import_highway_env():
    from carp_bench.extras import require_backend

    require_backend("highway")
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    return StraightLane, Road, RoadNetwork, IDMVehicle, Vehicle


def _classes(scenario: Scenario):
    """highway-env's Road and IDMVehicle, made periodic and given the scenario's IDM and
    MOBIL parameters (see the module docstring)."""
    StraightLane, Road, RoadNetwork, IDMVehicle, Vehicle = _import_highway_env()
    idm, mobil = scenario.idm, scenario.lane_change
    L, length = scenario.ring_length_m, scenario.vehicle_length_m

    class RingVehicle(IDMVehicle):
        LENGTH = length
        COMFORT_ACC_MAX = idm.max_accel_mps2
        COMFORT_ACC_MIN = -idm.comfort_decel_mps2
        TIME_WANTED = idm.time_headway_s
        DELTA = idm.exponent
        DISTANCE_WANTED = idm.min_gap_m
        POLITENESS = mobil.politeness
        LANE_CHANGE_MIN_ACC_GAIN = mobil.min_accel_gain_mps2
        LANE_CHANGE_MAX_BRAKING_IMPOSED = mobil.max_braking_imposed_mps2
        LANE_CHANGE_DELAY = mobil.decision_interval_s

        def lane_distance_to(self, other, lane=None) -> float:
            if not other:
                return np.nan
            return (other.position[0] - self.position[0]) % L - length

    class RingRoad(Road):
        #: set by the world: the ring's shared coordinates and reported lanes (N,)
        ring_x: np.ndarray
        ring_lanes: np.ndarray

        def neighbour_vehicles(self, vehicle, lane_index=None):
            lane_index = lane_index or vehicle.target_lane_index
            i = vehicle.ring_index
            others = self.ring_lanes == lane_index[2]
            others[i] = False
            if not others.any():
                return None, None
            d = self.ring_x - self.ring_x[i]
            front = int(np.argmin(np.where(others, d % L, np.inf)))
            rear = int(np.argmin(np.where(others, (-d) % L, np.inf)))
            return self.vehicles[front], self.vehicles[rear]

    network = RoadNetwork()
    for k in range(scenario.num_lanes):
        network.add_lane("a", "b", StraightLane([0.0, LANE_WIDTH_M * k],
                                                [L, LANE_WIDTH_M * k], speed_limit=None))
    return network, RingRoad, RingVehicle, Vehicle


class HighwayRingWorld(RingSimulation):
    """Each ring one highway-env ``Road`` of ``IDMVehicle`` s; humans change lanes by
    highway-env's MOBIL (see the module docstring for the road and the mapping).

    State as the numpy world's: ``_x`` (shared coordinate), ``_v``, ``_lane`` (the
    reported lane) ``(B, N)``, and :attr:`lane_changes` ``(B,)`` since each ring's reset.
    """

    name = "highway"
    max_batch_size = 32
    batch_limit_note = ("each ring is one highway-env Road of Python vehicles, so a world "
                        "of many rings is no faster than as many one-ring worlds; for "
                        "more rings run several worlds, e.g. one per process")
    max_lanes = None
    supports_gui = True
    measures_emissions = False
    frame_shape = (150, 600, 3)

    def __init__(self, scenario: Scenario, batch_size: int = 1, *, gui: bool = False) -> None:
        super().__init__(scenario, batch_size)
        #: Whether ring 0's pictures are shown in a pygame window (opened here).
        self.gui = bool(gui)
        self._picture = None
        self._network, self._road_cls, self._vehicle_cls, self._kinematics = _classes(scenario)
        shape = (self.batch_size, self.num_vehicles)
        self._x = np.zeros(shape)
        self._v = np.zeros(shape)
        self._lane = np.zeros(shape, dtype=np.intp)
        self._keep = np.zeros(shape, dtype=bool)
        #: Lane changes of each ring since its reset.
        self.lane_changes = np.zeros(self.batch_size, dtype=np.int64)
        self._roads: list = [None] * self.batch_size
        if self.gui:
            self._painter()

    def _painter(self):
        if self._picture is None:
            from carp_bench.world.highway_graphics import RingPicture

            self._picture = RingPicture(self.scenario, LANE_WIDTH_M, gui=self.gui)
        return self._picture

    def render_frame(self, b: int, advised, advice_mps) -> np.ndarray:
        """Ring ``b`` drawn by highway-env's renderer, ``(150, 600, 3)`` ``uint8`` RGB,
        centred on ``advised[0]`` (see :mod:`carp_bench.world.highway_graphics`); with
        ``gui=True`` ring 0's picture is also shown in the window.

        Args:
            b: the ring's index in ``[0, batch_size)``.
            advised: indices of the advised vehicles ``(k,)`` (drawn green).
            advice_mps: the advice in force for each ``(k,)`` [m/s] (NaN: none), written
                at the top with the first advised vehicle's speed.
        """
        if (isinstance(b, bool) or not isinstance(b, (int, np.integer))
                or not 0 <= b < self.batch_size):
            raise ValueError(f"b={b!r} is invalid; allowed: an int in [0, {self.batch_size})")
        if self._roads[b] is None:
            raise RuntimeError(f"ring {b} was drawn before its reset; call reset(rings=...) "
                               "with it first")
        return self._painter().draw(self._roads[b], self.gaps_m[b], self._v[b], advised,
                                    advice_mps, show=self.gui and b == 0)

    def reset(self, rings, positions_m, speeds_mps, lanes=None, lane_keeping=None) -> None:
        rings = np.asarray(rings, dtype=np.intp)
        self._x[rings] = np.mod(positions_m, self.scenario.ring_length_m)
        self._v[rings] = speeds_mps
        self._lane[rings] = 0 if lanes is None else lanes
        given = self._lane[rings]
        bad = given[(given < 0) | (given >= self.scenario.num_lanes)]
        if bad.size:
            raise ValueError(f"lanes={sorted(set(bad.tolist()))} (some of them) is invalid; "
                             f"allowed: ints in [0, {self.scenario.num_lanes})")
        self._keep[rings] = False if lane_keeping is None else lane_keeping
        self.lane_changes[rings] = 0
        for b in rings:
            self._roads[b] = self._build_road(b)
        self._state_changed()

    def _build_road(self, b: int):
        road = self._road_cls(network=self._network, np_random=np.random.RandomState(0),
                              record_history=False)
        road.ring_x = self._x[b]  # a view: the world's updates are the road's
        road.ring_lanes = self._lane[b].copy()
        v0 = self.scenario.idm.desired_speed_mps
        for i in range(self.num_vehicles):
            lane = int(self._lane[b, i])
            veh = self._vehicle_cls(road, [self._x[b, i], LANE_WIDTH_M * lane],
                                    speed=float(self._v[b, i]), target_speed=v0,
                                    target_lane_index=("a", "b", lane),
                                    enable_lane_change=not self._keep[b, i])
            veh.ring_index = i
            road.vehicles.append(veh)
        return road

    def step(self, next_speeds_mps, active=None) -> None:
        dt, L = self.scenario.step_s, self.scenario.ring_length_m
        rings = range(self.batch_size) if active is None else np.flatnonzero(active)
        for b in rings:
            if self._roads[b] is None:
                raise RuntimeError(f"ring {b} was stepped before its reset; call "
                                   "reset(rings=...) with it first")
            self._v[b] = next_speeds_mps[b]
            self._x[b] = np.mod(self._x[b] + self._v[b] * dt, L)
            self._step_road(b, dt)
        self._state_changed()

    def _step_road(self, b: int, dt: float) -> None:
        road, x, v = self._roads[b], self._x[b], self._v[b]
        step_kinematics = self._kinematics.step
        for i, veh in enumerate(road.vehicles):
            veh.speed = float(v[i])
            target_y = LANE_WIDTH_M * veh.target_lane_index[2]
            if (veh.lane_index == veh.target_lane_index and veh.heading == 0.0
                    and abs(veh.position[1] - target_y) < _SETTLED_M):
                veh.position[0] = x[i]
                veh.position[1] = target_y
                continue
            steering = np.clip(veh.steering_control(veh.target_lane_index),
                               -veh.MAX_STEERING_ANGLE, veh.MAX_STEERING_ANGLE)
            veh.action = {"steering": steering, "acceleration": 0.0}
            step_kinematics(veh, dt)  # lateral motion and highway-env's lane_index
            veh.position[0] = x[i]
            if (veh.lane_index == veh.target_lane_index
                    and abs(veh.position[1] - target_y) < _SETTLED_M
                    and abs(veh.heading) < _SETTLED_M):
                veh.position[1], veh.heading = target_y, 0.0
        lanes = road.ring_lanes
        for i, veh in enumerate(road.vehicles):
            if not veh.enable_lane_change:
                continue
            veh.timer += dt
            veh.change_lane_policy()
            lanes[i] = veh.target_lane_index[2]  # seen by those deciding after it
        old = self._lane[b]
        if (lanes != old).any():
            kept = undo_overlaps(x[None], lanes[None], old[None], self.scenario)[0]
            for i in np.flatnonzero(kept != lanes):
                road.vehicles[i].target_lane_index = ("a", "b", int(kept[i]))
            lanes[...] = kept
            self.lane_changes[b] += int((kept != old).sum())
            old[...] = kept

    def close(self) -> None:
        self._roads = [None] * self.batch_size
        if self._picture is not None:
            self._picture.close()  # the window, with gui=True
            self._picture = None
