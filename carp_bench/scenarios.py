"""Scenarios as data: a frozen dataclass per scenario and a registry of versioned ids.

A :class:`Scenario` fully describes a ring world: geometry, vehicle count, the human
driver model, time step, warm-up and horizon, the advice range and the normalisers of the
observation. Nothing about a scenario lives anywhere else, so two runs of the same
scenario id are the same experiment.

Register a new scenario with :func:`register_scenario`; look one up with
:func:`get_scenario`. Ids follow Gymnasium's ``namespace/Name-vN`` convention; a change
that alters results must get a new version.

Adding a scenario is one :class:`Scenario` plus :func:`register_scenario`::

    register_scenario(Scenario(id="me/Ring30-v0", ring_length_m=300.0, num_vehicles=30,
                               h_max_m=300.0, osl_speed_mps=6.0))

For a leaderboard add one protocol file and name it in the scenario
(``protocol_id="me/Ring30-v0/leaderboard"``); the file is found through
:func:`carp_bench.leaderboard.protocol.register_protocol_file` (the package's own
``leaderboard/protocols/*.json`` are known already).

Two fields say how the benchmark *uses* a scenario rather than what is simulated:
``osl_speed_mps`` and ``protocol_id``. They are listed in :data:`USAGE_FIELDS` and left
out of :meth:`Scenario.simulation_dict`, the part a protocol's hash covers, so setting
them never makes a published result stale.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field

__all__ = [
    "IDMParams",
    "LaneChangeParams",
    "Scenario",
    "register_scenario",
    "on_register",
    "get_scenario",
    "scenario_ids",
    "USAGE_FIELDS",
    "ADVISED_FOLLOWING",
    "VERSION0_DEFAULTS",
    "DEFAULT_SCENARIO",
]

#: Fields of :class:`Scenario` that only matter on a road of more than one lane; left out of
#: a single-lane scenario's :meth:`Scenario.simulation_dict`, so the hashes of the rings
#: published before lanes existed are unchanged.
LANE_FIELDS: tuple[str, ...] = ("num_lanes", "lane_change", "merge_lane_m", "ramp_share")

#: Fields of :class:`Scenario` that describe how the benchmark uses a scenario (its OSL
#: baseline, its leaderboard), not the simulated world; not part of a protocol's hash.
USAGE_FIELDS: tuple[str, ...] = ("osl_speed_mps", "best_constant_mps", "protocol_id")
#: The scenario every command, function and example uses unless told otherwise: version 1
#: of the paper's ring (``carp/Ring-v0`` is the paper-fidelity version).
DEFAULT_SCENARIO = "carp/Ring-v1"
#: How an advised vehicle carries out its driver's command (:attr:`Scenario.advised_following`).
ADVISED_FOLLOWING: tuple[str, ...] = ("track", "idm")
#: Fields that version 0 did not have, with the value that is version 0's behaviour: at
#: that value a field is left out of :meth:`Scenario.simulation_dict`, so every protocol
#: hash (and published result) of version 0 stays what it was before the field existed.
VERSION0_DEFAULTS: dict[str, object] = {"advised_following": "track",
                                        "advised_change_lanes": False, "num_advised": 1}


def _require(condition: bool, name: str, value, allowed: str) -> None:
    if not condition:
        raise ValueError(f"{name}={value!r} is invalid; allowed: {allowed}")


@dataclass(frozen=True)
class IDMParams:
    """Intelligent Driver Model parameters (Treiber, Hennecke & Helbing 2000)."""

    desired_speed_mps: float = 30.0  # v0 [m/s]
    time_headway_s: float = 1.0  # T [s]
    max_accel_mps2: float = 1.0  # a [m/s^2]
    comfort_decel_mps2: float = 1.5  # b [m/s^2]
    exponent: float = 4.0  # delta [-]
    min_gap_m: float = 2.0  # s0 [m]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            _require(math.isfinite(value) and value > 0, f.name, value, "a finite number > 0")


@dataclass(frozen=True)
class LaneChangeParams:
    """MOBIL lane changes (Kesting, Treiber & Helbing 2007) of the human drivers.

    A human in lane ``l`` moves to a neighbour lane ``l'`` when it is safe, the new
    follower's IDM acceleration after the change is ``>= -max_braking_imposed_mps2``, and
    it pays: ``a~_c - a_c + politeness * ((a~_n - a_n) + (a~_o - a_o)) > min_accel_gain_mps2``
    (``c`` the changer, ``n`` its new follower, ``o`` its old follower; ``~`` after the
    change; IDM accelerations without noise). Each human considers a change once every
    ``decision_interval_s``, staggered across vehicles, and keeps its new lane at least
    that long. The defaults are highway-env's ``IDMVehicle`` values (politeness 0, gain
    0.2 m/s^2, imposed braking 2 m/s^2, delay 1 s).
    """

    politeness: float = 0.0  # p [-]
    min_accel_gain_mps2: float = 0.2  # Delta a_th [m/s^2]
    max_braking_imposed_mps2: float = 2.0  # b_safe [m/s^2]
    decision_interval_s: float = 1.0  # [s]
    #: A human slower than this starts no lane change (highway-env's rule; a queue at
    #: rest does not reshuffle), except a merger leaving a merge lane [m/s].
    min_speed_mps: float = 1.0

    def __post_init__(self) -> None:
        _require(math.isfinite(self.politeness) and 0 <= self.politeness <= 1, "politeness",
                 self.politeness, "a number in [0, 1]")
        for name in ("min_accel_gain_mps2", "max_braking_imposed_mps2", "decision_interval_s"):
            value = getattr(self, name)
            _require(math.isfinite(value) and value > 0, name, value, "a finite number > 0")
        _require(math.isfinite(self.min_speed_mps) and self.min_speed_mps >= 0,
                 "min_speed_mps", self.min_speed_mps, "a finite number >= 0")


@dataclass(frozen=True)
class Scenario:
    """A ring road of one or more lanes with human (IDM + noise) drivers.

    Every number of SPEC section 2 is a field here; derived values are properties.

    Lanes. With ``num_lanes > 1`` the road is periodic and its lanes share one
    longitudinal coordinate (a straight multi-lane road whose end joins its start), so
    every lane is ``ring_length_m`` long; humans change lanes by MOBIL
    (:class:`LaneChangeParams`), advised vehicles keep their lane (the advice is a
    speed). Vehicle ``i`` starts in lane ``i % num_lanes``.

    Initial state ("queue start", SPEC Decision 4): all vehicles start at rest, bunched
    one behind the other with bumper gaps drawn uniformly from
    ``initial_gap_range_m`` (seeded), as if a queue were released from a stop; which
    vehicle is the queue's tail is drawn too (seeded), so the advised vehicles meet the
    wave at a random phase when the warm-up ends. From even
    spacing the paper's parameters need 6000-9000 steps to form stop-and-go waves; the
    released queue reaches the ring's stop-and-go limit cycle within the 900 warm-up
    steps in every seed we tried (speed spread about 5-6 m/s, vehicles at standstill).
    """

    id: str
    ring_length_m: float = 641.0
    num_vehicles: int = 40
    vehicle_length_m: float = 5.0
    step_s: float = 0.1
    warmup_steps: int = 900
    horizon_steps: int = 3000
    hold_steps_allowed: tuple[int, ...] = (50, 70, 100)
    max_advice_mps: float = 35.0
    v_max_mps: float = 35.0
    h_max_m: float = 654.0
    idm: IDMParams = field(default_factory=IDMParams)
    accel_noise_std_mps2: float = 0.2
    initial_gap_range_m: tuple[float, float] = (2.5, 3.5)
    # Kinematic limits of an advised vehicle (SUMO's passenger-car defaults).
    ego_max_accel_mps2: float = 2.6
    ego_max_decel_mps2: float = 4.5
    # Safety rule of an advised vehicle: Krauss safe speed with this reaction time and
    # standstill margin, chosen so that an IDM human never triggers it (tested).
    ego_safety_tau_s: float = 0.5
    ego_safety_margin_m: float = 1.0
    #: How an advised vehicle carries out its driver's command:
    #: ``"track"`` (version 0, the paper-fidelity rule): it moves toward the command
    #: within ``ego_max_accel_mps2`` / ``ego_max_decel_mps2`` and never faster than the
    #: Krauss safe speed (``ego_safety_tau_s``, ``ego_safety_margin_m``), which lets it
    #: follow at about 0.56 s; ``"idm"`` (version 1): it is an IDM vehicle with the
    #: humans' parameters and acceleration noise whose desired speed is the command, and
    #: brakes at most at ``ego_max_decel_mps2``; in both the hard bound keeps it from
    #: ever closing its gap (:mod:`carp_bench.behaviour.safety`).
    advised_following: str = "track"
    #: Advised vehicles the environments, the runner and the board use unless told
    #: otherwise (the road's default penetration; version 1 of a road of several lanes
    #: advises several, :func:`carp_bench.envs.placement.advised_indices` spreads them
    #: evenly round the road and over its lanes). Every advised vehicle has its own driver
    #: with its own sampled traits.
    num_advised: int = 1
    #: Whether advised drivers change lanes as the humans do (the same MOBIL, evaluated
    #: with the humans' IDM; version 1 of a road of several through lanes); ``False``: they
    #: keep the lane they start in (version 0: the advice is a speed). Only on a road of
    #: several lanes without a merge lane (a merge road's through road is one lane).
    advised_change_lanes: bool = False
    #: Number of lanes (1: the paper's single-lane ring).
    num_lanes: int = 1
    #: How humans change lanes when ``num_lanes > 1`` (unused on one lane).
    lane_change: LaneChangeParams = field(default_factory=LaneChangeParams)
    #: ``(start, end)`` [m]: the last lane exists only from ``start`` to ``end`` (an
    #: acceleration lane that ends in a merge; vehicles in it see its end as a standing
    #: obstacle and must change lanes before it; nobody starts in it); ``None``: every lane
    #: runs all round the ring.
    merge_lane_m: tuple[float, float] | None = None
    #: With a merge lane: the share of the humans that take it on every lap (an off-ramp
    #: loop feeding the on-ramp): each such human moves into the merge lane where it
    #: begins (when that place is free) and must merge back before its end. Every
    #: ``round(1 / ramp_share)``-th vehicle by index is one; advised vehicles never are.
    ramp_share: float = 0.0
    description: str = ""
    #: The OSL baseline's constant advice [m/s]: the best constant advice found by
    #: ``carp-bench osl-sweep`` (all vehicles' mean speed over the horizon, offset-0
    #: drivers; see README). ``None``: not known; the ``osl`` and ``followerstopper``
    #: policies then need an explicit speed.
    osl_speed_mps: float | None = None
    #: The best constant advice for the board's score (mean ego CF over the hold lengths),
    #: found by ``carp-bench constant-sweep`` on the scenario's development protocol
    #: [m/s]; the ``best-constant`` null of every board. ``None``: not known.
    best_constant_mps: float | None = None
    #: Id of the scenario's leaderboard protocol (the ``id`` inside its protocol file,
    #: e.g. ``"carp/Ring-v0/leaderboard"``); ``None``: the scenario has no board.
    protocol_id: str | None = None

    def __post_init__(self) -> None:
        _require(
            bool(re.fullmatch(r"[A-Za-z0-9_]+/[A-Za-z0-9_]+-v\d+", self.id)),
            "id",
            self.id,
            "'namespace/Name-vN'",
        )
        _require(isinstance(self.num_vehicles, int) and self.num_vehicles >= 2,
                 "num_vehicles", self.num_vehicles, "an int >= 2")
        for name in ("ring_length_m", "vehicle_length_m", "step_s", "max_advice_mps",
                     "v_max_mps", "h_max_m", "ego_max_accel_mps2", "ego_max_decel_mps2",
                     "ego_safety_tau_s", "ego_safety_margin_m"):
            value = getattr(self, name)
            _require(math.isfinite(value) and value > 0, name, value, "a finite number > 0")
        _require(self.accel_noise_std_mps2 >= 0, "accel_noise_std_mps2",
                 self.accel_noise_std_mps2, "a number >= 0")
        for name in ("warmup_steps", "horizon_steps"):
            value = getattr(self, name)
            _require(isinstance(value, int) and value >= 0, name, value, "an int >= 0")
        _require(self.horizon_steps >= 1, "horizon_steps", self.horizon_steps, "an int >= 1")
        lo, hi = self.initial_gap_range_m
        _require(0 < lo <= hi, "initial_gap_range_m", self.initial_gap_range_m,
                 "0 < low <= high")
        _require(isinstance(self.num_lanes, int) and not isinstance(self.num_lanes, bool)
                 and self.num_lanes >= 1, "num_lanes", self.num_lanes, "an int >= 1")
        _require(isinstance(self.lane_change, LaneChangeParams), "lane_change",
                 self.lane_change, "a LaneChangeParams")
        if self.merge_lane_m is not None:
            _require(self.num_lanes >= 2 and len(self.merge_lane_m) == 2
                     and 0 <= self.merge_lane_m[0] < self.merge_lane_m[1] <= self.ring_length_m,
                     "merge_lane_m", self.merge_lane_m,
                     "None, or (start, end) with 0 <= start < end <= ring_length_m on a road "
                     "of num_lanes >= 2")
        _require(isinstance(self.ramp_share, (int, float)) and 0 <= self.ramp_share <= 1
                 and (self.ramp_share == 0 or self.merge_lane_m is not None), "ramp_share",
                 self.ramp_share, "a fraction in [0, 1], above 0 only with a merge lane")
        _require(self.vehicles_per_lane * (self.vehicle_length_m + hi) < self.ring_length_m,
                 "num_vehicles", self.num_vehicles,
                 "few enough that the initial queue fits on the ring (ceil(num_vehicles / "
                 "num_lanes) * (vehicle_length_m + the largest initial gap) < ring_length_m)")
        _require(len(self.hold_steps_allowed) >= 1
                 and all(isinstance(h, int) and h >= 1 for h in self.hold_steps_allowed),
                 "hold_steps_allowed", self.hold_steps_allowed, "a tuple of ints >= 1")
        for name in ("osl_speed_mps", "best_constant_mps"):
            value = getattr(self, name)
            if value is not None:
                _require(isinstance(value, (int, float)) and not isinstance(value, bool)
                         and math.isfinite(value) and 0 <= value <= self.max_advice_mps,
                         name, value,
                         f"None or a speed in [0, max_advice_mps={self.max_advice_mps}] m/s")
        _require(self.advised_following in ADVISED_FOLLOWING, "advised_following",
                 self.advised_following, f"one of {list(ADVISED_FOLLOWING)}")
        _require(isinstance(self.num_advised, int) and not isinstance(self.num_advised, bool)
                 and 1 <= self.num_advised <= self.num_vehicles, "num_advised",
                 self.num_advised, f"an int in [1, num_vehicles={self.num_vehicles}]")
        _require(isinstance(self.advised_change_lanes, bool) and (
            not self.advised_change_lanes or (self.num_lanes > 1 and self.merge_lane_m is None)),
            "advised_change_lanes", self.advised_change_lanes,
            "False, or True on a road of num_lanes >= 2 without a merge lane")
        _require(self.protocol_id is None or (isinstance(self.protocol_id, str)
                                              and bool(self.protocol_id)),
                 "protocol_id", self.protocol_id, "None or a non-empty protocol id")

    @property
    def total_steps(self) -> int:
        """Warm-up plus horizon, in simulation steps."""
        return self.warmup_steps + self.horizon_steps

    def holds(self, hold_steps: int) -> int:
        """Advisor decisions (holds) in one episode: ``ceil(horizon_steps / hold_steps)`` (the
        last hold is shorter when ``hold_steps`` does not divide the horizon)."""
        return -(-self.horizon_steps // int(hold_steps))

    @property
    def start_lanes(self) -> int:
        """Lanes the initial queue fills: all but a merge lane."""
        return self.num_lanes - (self.merge_lane_m is not None)

    @property
    def vehicles_per_lane(self) -> int:
        """Vehicles in the most crowded lane of the initial queue."""
        return -(-self.num_vehicles // self.start_lanes)

    @property
    def road_gap_total_m(self) -> float:
        """Sum of all bumper-to-bumper gaps while every lane holds a vehicle; constant on
        a single-lane ring [m]."""
        return self.num_lanes * self.ring_length_m - self.num_vehicles * self.vehicle_length_m

    @property
    def mean_gap_m(self) -> float:
        """Mean bumper-to-bumper gap, the (constant) headway term of R_RP [m]."""
        return self.road_gap_total_m / self.num_vehicles

    def simulation_dict(self) -> dict:
        """Every field as plain data (``dataclasses.asdict``) less :data:`USAGE_FIELDS`
        (and :data:`LANE_FIELDS` on one lane, where they decide nothing, and the fields of
        :data:`VERSION0_DEFAULTS` at version 0's value): what decides the simulated
        episodes, and what a protocol's hash covers."""
        data = dataclasses.asdict(self)
        for name in USAGE_FIELDS + (LANE_FIELDS if self.num_lanes == 1 else ()):
            del data[name]
        for name, value in VERSION0_DEFAULTS.items():
            if data[name] == value:  # the hashes published before the field stay valid
                del data[name]
        return data

    def replace(self, **changes) -> "Scenario":
        """A copy with some fields changed (validated again).

        A copy under a new ``id`` is another scenario: its :data:`USAGE_FIELDS` (OSL speed,
        protocol) are ``None`` unless ``changes`` sets them, since they were found for, or
        published with, this scenario.
        """
        if changes.get("id", self.id) != self.id:
            for name in USAGE_FIELDS:
                changes.setdefault(name, None)
        return dataclasses.replace(self, **changes)


_REGISTRY: dict[str, Scenario] = {}


#: Called with every scenario :func:`register_scenario` adds from then on
#: (``carp_bench`` adds the one that gives the scenario its Gymnasium id).
_ON_REGISTER: list = []


def on_register(callback) -> None:
    """Call ``callback(scenario)`` for each scenario registered from now on."""
    _ON_REGISTER.append(callback)


def register_scenario(scenario: Scenario, *, overwrite: bool = False) -> Scenario:
    """Add ``scenario`` to the registry under ``scenario.id`` (and, once ``carp_bench`` is
    imported, as a Gymnasium id: ``gymnasium.make(scenario.id)``)."""
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    if scenario.id in _REGISTRY and not overwrite:
        raise ValueError(f"scenario {scenario.id!r} is already registered")
    _REGISTRY[scenario.id] = scenario
    for callback in _ON_REGISTER:
        callback(scenario)
    return scenario


def get_scenario(scenario: str | Scenario) -> Scenario:
    """The registered scenario with this id (a :class:`Scenario` passes through)."""
    if isinstance(scenario, Scenario):
        return scenario
    try:
        return _REGISTRY[scenario]
    except (KeyError, TypeError):
        raise ValueError(
            f"scenario={scenario!r} is unknown; registered scenarios: {scenario_ids()}"
        ) from None


def scenario_ids() -> list[str]:
    """Ids of all registered scenarios, sorted."""
    return sorted(_REGISTRY)


register_scenario(
    Scenario(
        id="carp/Ring-v0",
        description=(
            "The paper's ring: 40 vehicles on a 641 m single-lane ring (lane centre), "
            "IDM humans with N(0, 0.2^2) m/s^2 acceleration noise, 0.1 s steps, 900 "
            "warm-up steps and a 3000-step scored horizon."
        ),
        # The paper's network gave 8.65 m/s; this ring's sweep peaks at 7.5 m/s.
        osl_speed_mps=7.5,
        # `carp-bench constant-sweep` 0:35:1 x70, then 14:16:0.25 x140: CF 5.75 at 15 (+0.065 ± 0.024 over 14)
        best_constant_mps=15.0,
        protocol_id="carp/Ring-v0/leaderboard",
    )
)
register_scenario(
    Scenario(
        id="carp/Ring22-v0",
        ring_length_m=230.0,
        num_vehicles=22,
        h_max_m=230.0,
        description=(
            "Sugiyama et al. (2008)'s experiment: 22 vehicles on a 230 m ring, otherwise "
            "as carp/Ring-v0."
        ),
    )
)
# Version 1 (SPEC section 11): the advised vehicle carries out its driver's command with
# the humans' own car-following (IDM whose desired speed is the command), so advising a
# high speed no longer buys a short headway; everything else as version 0.
register_scenario(
    _REGISTRY["carp/Ring-v0"].replace(
        id="carp/Ring-v1",
        advised_following="idm",
        # OSL sweep on the development protocol (stream "sweep", 40 episodes, offset-0
        # drivers, δ = 50): all-vehicle mean speed 6.88 m/s at 7.75 m/s, paired -0.06 at
        # 7.5 and -0.15 at 8.0 (idm: 6.28 from 10 m/s up)
        osl_speed_mps=7.75,
        # carp-bench constant-sweep --scenario carp/Ring-v1 (development stream "sweep",
        # 70 episodes, 0:35:1 m/s): mean ego CF 5.650 at 15 m/s, +0.069 ± 0.029 over the
        # runner-up 14 m/s; advice from 20 m/s up is no advice (5.47-5.49)
        best_constant_mps=15.0,
        description=(
            "carp/Ring-v0 with the version-1 driver: the advised vehicle is an IDM vehicle "
            "with the humans' parameters whose desired speed is its driver's command "
            "(version 1 of the driver), so it keeps a human's headway whatever it is advised."
        ),
        protocol_id="carp/Ring-v1/leaderboard",
    )
)
register_scenario(
    _REGISTRY["carp/Ring22-v0"].replace(
        id="carp/Ring22-v1",
        advised_following="idm",
        description=("carp/Ring22-v0 (Sugiyama's 22 vehicles on 230 m) with the version-1 "
                     "driver of carp/Ring-v1."),
    )
)
register_scenario(
    Scenario(
        id="carp/RingTwoLane-v0",
        # OSL sweep, 1-13 m/s: slow advice (others pass the advised vehicle in the other
        # lane) gives the best all-vehicle mean speed, 6.11 m/s at 3 m/s vs 5.77 at 10.
        osl_speed_mps=3.0,
        # `carp-bench constant-sweep` 0:35:1 x70 (19), then 15:23:1 x140: CF 5.01 at 18, flat 16-21 (+0.004 ± 0.034)
        best_constant_mps=18.0,
        protocol_id="carp/RingTwoLane-v0/leaderboard",
        num_lanes=2,
        num_vehicles=88,
        description=(
            "carp/Ring-v0 with a second lane: 88 vehicles (44 a lane, 10 % denser than "
            "Ring-v0: at 40 a lane only about 3 seeds in 4 have a vehicle near standstill "
            "at the end of the warm-up) on a 641 m two-lane ring; humans change lanes by "
            "MOBIL with highway-env's parameters; the lanes' queues start half a ring "
            "apart, so their waves are out of phase."
        ),
    )
)
register_scenario(
    Scenario(
        id="carp/Highway-v0",
        # OSL sweep, 2-13 m/s: 7.78 m/s all-vehicle mean speed at 8 m/s, within noise of
        # 7-10 m/s (7.72-7.76).
        osl_speed_mps=8.0,
        # `carp-bench constant-sweep` 0:35:1 x70: CF 7.654 at 25, flat from 24 up (+0.001 ± 0.013 over 27)
        best_constant_mps=25.0,
        protocol_id="carp/Highway-v0/leaderboard",
        num_lanes=3,
        num_vehicles=180,
        ring_length_m=1000.0,
        h_max_m=1000.0,
        description=(
            "A dense three-lane highway, 1 km long and periodic (its end joins its start): "
            "180 vehicles, 60 per lane and km (Ring-v0's density), MOBIL lane changes; "
            "stop-and-go by the end of the warm-up."
        ),
    )
)
register_scenario(
    Scenario(
        id="carp/Merge-v0",
        # OSL sweep, 4-30 m/s: the all-vehicle mean speed is flat from 14 m/s up (a
        # constant advice cannot help at a merge); 16 m/s is the sweep's best.
        osl_speed_mps=16.0,
        # `carp-bench constant-sweep` 0:35:1 x70: CF 4.965 at 24, flat from 22 up (+0.001 ± 0.006 over 27)
        best_constant_mps=24.0,
        protocol_id="carp/Merge-v0/leaderboard",
        num_lanes=2,
        num_vehicles=30,
        merge_lane_m=(300.0, 450.0),
        ramp_share=0.25,
        warmup_steps=1500,
        description=(
            "An on-ramp merge on carp/Ring-v0's 641 m ring: 30 vehicles (too few for waves "
            "on the plain ring: none below 3 m/s after 1500 steps), a 150 m merge lane from "
            "300 m to 450 m, and every 4th human driving an off-ramp loop into it each lap; "
            "humans beside it let mergers in. The merge is the bottleneck: stop-and-go by "
            "the end of a 1500-step warm-up."
        ),
    )
)
# Version 1 of the roads of several lanes (SPEC section 12): penetration tasks. The
# version-1 driver of carp/Ring-v1, several advised vehicles spread round the road and
# over its lanes, each with its own driver, changing lanes by the humans' MOBIL; their
# boards rank by the system score (protocol "score": "system_cf"). The penetrations were
# chosen on the development protocol so that the privileged reference (oracle-offset,
# v* swept for the system score) beats both nulls: 9 of 88 on the two-lane ring left it
# level with the best constant advice, 18 (20 %) put it ahead; on the highway 18 of 180
# (10 %) did, 36 did less; the merge road needs 6 of 30 (20 %) and its reference's margin
# is small (the merge's capacity, not a wave, limits it).
register_scenario(
    _REGISTRY["carp/RingTwoLane-v0"].replace(
        id="carp/RingTwoLane-v1",
        protocol_id="carp/RingTwoLane-v1/leaderboard",
        # The privileged reference's v*: `carp-bench constant-sweep --oracle` 5:15:1 x70 on
        # the development stream "sweep" (δ = 50; constant advice does the same at every δ),
        # by the board's system score: 5.446 at 7 m/s (+0.118 ± 0.027 over 8)
        osl_speed_mps=7.0,
        # `carp-bench constant-sweep` 6:26:2 x70, the same episodes: 5.228 at 12 m/s (+0.057 ± 0.043 over 14)
        best_constant_mps=12.0,
        advised_following="idm",
        num_advised=18,
        advised_change_lanes=True,
        description=(
            "carp/RingTwoLane-v0 as a penetration task: 18 of its 88 vehicles (20 %) are "
            "advised, spread round the ring and over both lanes, each with its own driver "
            "(the version-1 driver of carp/Ring-v1) and changing lanes by the humans' MOBIL."
        ),
    )
)
register_scenario(
    _REGISTRY["carp/Highway-v0"].replace(
        id="carp/Highway-v1",
        protocol_id="carp/Highway-v1/leaderboard",
        # The privileged reference's v*: `carp-bench constant-sweep --oracle` 5:15:1 x70 on
        # the development stream "sweep" (δ = 50; constant advice does the same at every δ),
        # by the board's system score: 7.036 at 10 m/s (+0.016 ± 0.019 over 9)
        osl_speed_mps=10.0,
        # `carp-bench constant-sweep` 6:26:2 x70, the same episodes: 6.921 at 14 m/s (+0.034 ± 0.030 over 16)
        best_constant_mps=14.0,
        advised_following="idm",
        num_advised=18,
        advised_change_lanes=True,
        description=(
            "carp/Highway-v0 as a penetration task: 18 of its 180 vehicles (10 %) are "
            "advised, spread along the road and over its three lanes, each with its own "
            "driver (the version-1 driver of carp/Ring-v1) and changing lanes by the "
            "humans' MOBIL."
        ),
    )
)
register_scenario(
    _REGISTRY["carp/Merge-v0"].replace(
        id="carp/Merge-v1",
        protocol_id="carp/Merge-v1/leaderboard",
        # The privileged reference's v*: `carp-bench constant-sweep --oracle` 5:15:1 x70 on
        # the development stream "sweep" (δ = 50; constant advice does the same at every δ),
        # by the board's system score: 4.807 at 12 m/s (+0.000 ± 0.002 over 11)
        osl_speed_mps=12.0,
        # `carp-bench constant-sweep` 6:26:2 x70, the same episodes: 4.781 at 20 m/s (+0.001 ± 0.003 over 18)
        best_constant_mps=20.0,
        advised_following="idm",
        num_advised=6,
        description=(
            "carp/Merge-v0 as a penetration task: 6 of its 30 vehicles (20 %) are advised, "
            "spread round the through road (one lane, so they keep it; none takes the "
            "ramp), each with its own driver (the version-1 driver of carp/Ring-v1)."
        ),
    )
)
