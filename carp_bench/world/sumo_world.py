"""SUMO backends: the ring simulated by a real SUMO, through libsumo or TraCI.

Two backends share one implementation:

* ``backend="sumo"`` (:class:`SumoRingWorld`): SUMO linked into the process through
  ``libsumo`` (fast). libsumo holds **one simulation per process**: a second live
  ``sumo`` world in the same process raises :class:`RuntimeError`. Run several with
  ``backend="traci"``, or one per process (e.g. ``gymnasium.make_vec(...,
  vectorization_mode="async")``). ``batch_size`` must be 1.
* ``backend="traci"`` (:class:`TraciRingWorld`): each ring is its own ``sumo`` process
  driven over a TraCI socket (slower: one round trip per vehicle whose speed changed, per
  step). Any number per process, and ``batch_size > 1`` (one SUMO process per ring).

What SUMO does and does not decide. Behaviour (IDM humans with noise, the simulated
driver, the safety rule) is computed above the backend, from the state SUMO reports, by
the same code as for the numpy backend. Every step each vehicle gets its end-of-step
speed with ``vehicle.setSpeed`` under speed mode :data:`SPEED_MODE` (= 32, "all checks
off" in SUMO's TraCI documentation: SUMO neither caps the speed at its own safe speed nor
at its acceleration limits), lane-change mode 0 on one lane, and SUMO moves it with its default
semi-implicit Euler update (``--step-method.ballistic false``), ``x' = x + v' dt``. A
speed set this way holds until changed, so only changed speeds are sent. After each step
the world checks that SUMO applied exactly the commanded speeds.

SUMO's own checks stay on: collision detection (``--collision.action warn``, with
``--collision.mingap-factor 0`` so only a real overlap is a collision, as for the numpy
backend); collisions SUMO detects are reported by :meth:`collisions` together with the
gap check. Teleports are disabled (``--time-to-teleport -1``).

Several lanes (``scenario.num_lanes > 1``). The humans' lane changes are SUMO's own,
by its default model LC2013 (lane-change mode :data:`HUMAN_LANE_CHANGE_MODE`: strategic,
cooperative and speed-gain changes, no keep-right changes; parameters
:data:`LC2013_PARAMS`); the vehicles of reset's ``lane_keeping`` (version 0's advised
vehicles) get lane-change mode 0, the others (version 1's advised vehicles among them)
the humans' mode and parameters. Speeds stay imposed as above, so LC2013 only picks
lanes: SUMO's car-following model, which it consults for the speeds it anticipates in
each lane and for the gaps it deems safe, is SUMO's IDM with the humans' IDM parameters
and desired speed (``desiredMaxSpeed``). Changes are instantaneous (no sublane model, no
``--lanechange.duration``) and happen in SUMO's step after the move, as in the numpy
world. Initial lanes come from reset's ``lanes`` (``departLane``; SUMO's lane 0 is the
rightmost); :attr:`~RingSimulation.lanes` is ``vehicle.getLaneIndex`` after each step and
``lane_changes`` ``(B,)`` counts each ring's changes since its reset. The lanes of an
edge have one length, so the lanes share the longitudinal coordinate as in the numpy
world. No merge lane (``supports_merge_lane = False``). Measured on carp/RingTwoLane-v0,
carp/Highway-v0 and carp/RingTwoLane-v1 (``tests/test_sumo.py``): speeds, spreads and
standstill fractions as with the numpy world's MOBIL, but a third to a half as many
lane changes in the warm-up (almost all as the initial queues are released; LC2013,
unlike ``LaneChangeParams.min_speed_mps``, also changes lanes below 1 m/s).

Network. A ring of four edges of ``num_lanes`` lanes whose lengths (set explicitly, not
from the drawn shape) sum to exactly ``ring_length_m``, without internal junction lanes, built
with ``netconvert`` found through ``sumolib``/the ``eclipse-sumo`` wheel and cached per
geometry and lane count in :func:`cache_dir` (the single-lane ring's cache key is that
of every release before lanes). A vehicle's ring position is the start offset of its edge
plus its lane position, so positions match the numpy backend's to rounding (measured:
2e-11 m and 3e-12 m/s after a whole carp/Ring-v0 episode). Vehicles loop on a route
that repeats the ring 200 times (more than an episode drives); a vehicle two laps from
its route's end gets the route afresh, so any episode length works. Each reset reloads
the simulation with freshly placed vehicles.

Failures. Anything SUMO raises, a teleport, a vehicle leaving the network, SUMO not
applying a commanded speed or moving a vehicle that keeps its lane raises
:class:`SimulationError` (a ``RuntimeError``) from
:meth:`~SumoRingWorld.reset`/:meth:`~SumoRingWorld.step`; it propagates out of
``RingCore.step``/``reset`` and the env's ``step``/``reset``. Catch it (it is importable
without SUMO installed) to flag the episode; the world stays usable after the next reset.

Emissions. :meth:`extra_metrics` gives each vehicle's fuel and CO2 of the last step
[mg], from SUMO's default emission model (HBEFA4, class ``HBEFA4/PC_petrol_Euro-4``):
``getFuelConsumption``/``getCO2Emission`` [mg/s] times ``step_s``.

GUI. ``gui=True`` runs ``sumo-gui`` (through TraCI, for both backends: libsumo cannot
drive the GUI). It needs a display (``$DISPLAY`` or ``$WAYLAND_DISPLAY``); without one it
raises :class:`RuntimeError`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import shutil
import subprocess
import tempfile
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from carp_bench.scenarios import Scenario
from carp_bench.world.base import RingSimulation, SimulationError

__all__ = [
    "SimulationError",
    "SumoRingWorld",
    "TraciRingWorld",
    "RingNetwork",
    "build_ring_network",
    "cache_dir",
    "sumo_binary",
    "SUMO_VERSION",
    "SPEED_MODE",
    "LANE_CHANGE_MODE",
    "HUMAN_LANE_CHANGE_MODE",
    "LC2013_PARAMS",
    "EMISSION_CLASS",
]

#: The SUMO release the backends are pinned to (``carp-bench[sumo]``).
SUMO_VERSION = "1.28.0"
#: TraCI speed mode: 32 = every check off (safe speed, acceleration and deceleration
#: bounds, right of way), so ``setSpeed`` values are applied exactly.
SPEED_MODE = 32
#: TraCI lane-change mode of a vehicle that keeps its lane: no lane changes of any kind
#: (every vehicle on one lane; advised vehicles, ``lane_keeping``, on several).
LANE_CHANGE_MODE = 0
#: TraCI lane-change mode of a human on several lanes (bits as in SUMO's TraCI
#: documentation, "lane change mode 0xb6"): strategic (bits 0-1), cooperative (2-3) and
#: speed-gain (4-5) changes each 01, "if not in conflict with a TraCI request"; no
#: keep-right changes (6-7 = 00: the ring's lanes are symmetric, as for MOBIL here);
#: bits 8-9 = 10 (respect the speed/brake gaps of others; they only concern changes
#: asked for over TraCI, and none are); no sublane changes (10-11 = 00). SUMO's default,
#: 1621 = 0b011001010101, differs in the keep-right and sublane bits. The speed mode
#: (:data:`SPEED_MODE`) still imposes every speed: LC2013's own speed adaptations (to
#: open a gap, to avoid overtaking on the right) are overridden, and the world checks
#: every step that the commanded speeds were applied.
HUMAN_LANE_CHANGE_MODE = 0b0010_0001_0101  # = 533
#: LC2013 parameters of the humans on several lanes, the closest to the scenario's MOBIL
#: (:class:`~carp_bench.scenarios.LaneChangeParams`: symmetric lanes, changes for speed):
#: SUMO's defaults for strategic, cooperative and speed-gain changes, no keep-right
#: motive (``lcKeepRight=0``), the same deliberation for speed gain to either side
#: (``lcSpeedGainRight=1``; SUMO's default 0.1 makes right changes rarer) and overtaking
#: on either side allowed (``lcOvertakeRight=1``).
LC2013_PARAMS = {"lcStrategic": 1.0, "lcCooperative": 1.0, "lcSpeedGain": 1.0,
                 "lcKeepRight": 0.0, "lcSpeedGainRight": 1.0, "lcOvertakeRight": 1.0}
#: SUMO emission class of every vehicle (SUMO 1.28's default passenger car).
EMISSION_CLASS = "HBEFA4/PC_petrol_Euro-4"
#: Edges the ring is cut into.
NUM_EDGES = 4
#: Bumped when the generated network changes (part of the cache key).
_GENERATOR_VERSION = 1
#: Lane speed limit and vehicle maximum speed in SUMO [m/s], far above any commanded
#: speed (under speed mode 32 SUMO does not cap at them anyway: 500 m/s is applied).
_SUMO_SPEED_CAP_MPS = 100.0
#: Laps of the looping route beyond the first (SUMO's route ``repeat``). A vehicle
#: within two laps of the route's end gets the route afresh, so episodes of any length run.
_ROUTE_REPEATS = 200
_SPEED_TOLERANCE_MPS = 1e-9

_STEP_VARS = None  # filled lazily with TraCI constants


# SimulationError lives in world.base (any backend may raise it); re-exported here.


# ---------------------------------------------------------------------- files and binaries
def cache_dir() -> Path:
    """Where generated SUMO networks are cached.

    ``$CARP_BENCH_CACHE`` if set, else ``$XDG_CACHE_HOME/carp-bench``, else
    ``~/.cache/carp-bench``.
    """
    explicit = os.environ.get("CARP_BENCH_CACHE")
    if explicit:
        return Path(explicit).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "carp-bench"


def sumo_binary(name: str) -> str:
    """Path of the SUMO executable ``name`` (``sumo``, ``sumo-gui``, ``netconvert``).

    Looked up with ``sumolib.checkBinary`` (``<NAME>_BINARY``, ``$SUMO_HOME/bin``, then the
    ``eclipse-sumo`` wheel's ``bin``); no reliance on ``$PATH``.
    """
    from carp_bench.extras import install_hint, require_extras

    require_extras("sumo", for_what="the SUMO backends", modules=("sumolib",))
    import sumolib

    binary = sumolib.checkBinary(name)
    if not os.path.isfile(binary):
        try:  # the eclipse-sumo wheel, explicitly
            import sumo

            candidate = os.path.join(sumo.SUMO_HOME, "bin", name)
            if os.path.isfile(candidate):
                return candidate
        except (ImportError, AttributeError):
            pass
        raise FileNotFoundError(
            f"SUMO executable {name!r} not found (sumolib.checkBinary gave {binary!r}); "
            f"install the pinned wheels: {install_hint('sumo')}")
    return binary


@dataclass(frozen=True)
class RingNetwork:
    """A generated ring network: its file and the edges in driving order."""

    net_file: Path
    edge_ids: tuple[str, ...]
    edge_lengths_m: tuple[float, ...]
    edge_offsets_m: tuple[float, ...]  # ring position where each edge starts
    ring_length_m: float


def _edge_lengths(ring_length_m: float) -> list[float]:
    """Edge lengths summing to exactly ``ring_length_m`` in floating point.

    The first edges are multiples of 1/64 m (exact in binary), the last one takes the
    rest, so every partial sum and the total are exact.
    """
    quarter = math.floor(ring_length_m / NUM_EDGES * 64.0) / 64.0
    lengths = [quarter] * (NUM_EDGES - 1)
    lengths.append(ring_length_m - sum(lengths))
    if sum(lengths) != ring_length_m or min(lengths) <= 0:
        raise ValueError(f"ring_length_m={ring_length_m!r} cannot be cut into {NUM_EDGES} "
                         f"edges exactly; allowed: a length > 1 m")
    return lengths


def _network_key(scenario: Scenario) -> dict:
    key = {"generator": _GENERATOR_VERSION, "sumo": SUMO_VERSION, "edges": NUM_EDGES,
           "ring_length_m": repr(float(scenario.ring_length_m)),
           "lane_speed_mps": repr(_SUMO_SPEED_CAP_MPS)}
    if scenario.num_lanes > 1:  # absent on one lane: that network keeps its cache entry
        key["lanes"] = int(scenario.num_lanes)
    return key


def build_ring_network(scenario: Scenario) -> RingNetwork:
    """The ring network of ``scenario``, generated with netconvert or taken from the cache.

    Safe when several processes build the same network at once (each builds in its own
    temporary folder; the first to finish publishes it).
    """
    L = float(scenario.ring_length_m)
    lengths = _edge_lengths(L)
    offsets = [0.0] + list(itertools.accumulate(lengths))[:-1]
    edge_ids = tuple(f"e{k}" for k in range(NUM_EDGES))
    key = _network_key(scenario)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    root = cache_dir() / f"sumo-{SUMO_VERSION}"
    final = root / f"ring-{digest}"
    net_file = final / "ring.net.xml"
    if not net_file.is_file():
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=root))
        try:
            _write_ring_sources(tmp, L, lengths, int(scenario.num_lanes))
            result = subprocess.run(
                [sumo_binary("netconvert"), "--node-files", str(tmp / "ring.nod.xml"),
                 "--edge-files", str(tmp / "ring.edg.xml"), "--output-file",
                 str(tmp / "ring.net.xml"), "--no-internal-links", "true",
                 "--no-turnarounds", "true", "--offset.disable-normalization", "true",
                 "--precision", "17", "--no-warnings", "true"],
                capture_output=True, text=True)
            if result.returncode != 0 or not (tmp / "ring.net.xml").is_file():
                raise SimulationError(f"netconvert failed for the ring of {L} m and "
                                      f"{scenario.num_lanes} lane(s):\n"
                                      f"{result.stdout}\n{result.stderr}")
            (tmp / "key.json").write_text(json.dumps(key, indent=1, sort_keys=True))
            try:
                os.replace(tmp, final)  # atomic; fails if another process won the race
            except OSError:
                if not net_file.is_file():
                    raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return RingNetwork(net_file, edge_ids, tuple(lengths), tuple(offsets), L)


def _write_ring_sources(folder: Path, L: float, lengths: list[float],
                        num_lanes: int = 1) -> None:
    """Plain-XML nodes and edges of the ring (a circle of circumference ``L``) of
    ``num_lanes`` lanes; an edge's explicit ``length`` is that of each of its lanes."""
    radius = L / (2.0 * math.pi)
    bounds = [0.0] + list(itertools.accumulate(lengths))

    def point(s: float) -> tuple[float, float]:
        a = 2.0 * math.pi * s / L
        return radius * math.cos(a), radius * math.sin(a)

    nodes = ["<nodes>"]
    for k in range(NUM_EDGES):
        x, y = point(bounds[k])
        nodes.append(f'    <node id="n{k}" x="{x:.6f}" y="{y:.6f}" type="priority"/>')
    nodes.append("</nodes>\n")
    (folder / "ring.nod.xml").write_text("\n".join(nodes))
    edges = ["<edges>"]
    for k in range(NUM_EDGES):
        shape = " ".join("%.6f,%.6f" % point(bounds[k] + (bounds[k + 1] - bounds[k]) * j / 16)
                         for j in range(17))
        edges.append(f'    <edge id="e{k}" from="n{k}" to="n{(k + 1) % NUM_EDGES}" '
                     f'numLanes="{num_lanes}" speed="{_SUMO_SPEED_CAP_MPS!r}" '
                     f'length="{lengths[k]!r}" shape="{shape}"/>')
    edges.append("</edges>\n")
    (folder / "ring.edg.xml").write_text("\n".join(edges))


# ---------------------------------------------------------------------- the worlds
_libsumo_owner: "weakref.ref[SumoRingWorld] | None" = None
_libsumo_owner_pid: int | None = None
_instance_counter = itertools.count()


def _claim_libsumo(world: "SumoRingWorld") -> None:
    global _libsumo_owner, _libsumo_owner_pid
    owner = _libsumo_owner() if _libsumo_owner is not None else None
    if owner is not None and _libsumo_owner_pid == os.getpid() and not owner._closed:
        raise RuntimeError(
            "libsumo runs one simulation per process and a backend='sumo' world is still "
            "open in this one. Close it first (env.close() / world.close()), or use "
            "backend='traci' (several simulations per process, slower), or run each env "
            "in its own process, e.g. gymnasium.make_vec(..., vectorization_mode='async').")
    import libsumo

    stale = _libsumo_owner is not None and (owner is None or owner._closed
                                            or _libsumo_owner_pid != os.getpid())
    if stale:
        # ours, but its world was collected, or a copy inherited through fork
        if libsumo.isLoaded():
            try:
                libsumo.close()
            except Exception:  # noqa: BLE001 - best effort on a stale copy
                pass
    if libsumo.isLoaded():
        raise RuntimeError(
            "libsumo already has a simulation loaded in this process (started outside "
            "carp-bench?); libsumo runs one simulation per process. Call libsumo.close() "
            "first, or use backend='traci'.")
    _libsumo_owner = weakref.ref(world)
    _libsumo_owner_pid = os.getpid()


def _release_libsumo(world: "SumoRingWorld") -> None:
    global _libsumo_owner, _libsumo_owner_pid
    if _libsumo_owner is not None and _libsumo_owner() is world:
        _libsumo_owner = None
        _libsumo_owner_pid = None


def _start_traci(cmd: list[str], timeout_s: float = 60.0):
    """Start ``cmd`` as a TraCI server on a free port and connect to it.

    Like ``traci.start`` but polls the port every 20 ms instead of sleeping a second
    first, registers no global label (so any number coexist), and retries with another
    port if the chosen one was taken meanwhile.
    """
    import time

    import traci
    from sumolib.miscutils import getFreeSocketPort

    last_error = None
    for _attempt in range(5):
        port = getFreeSocketPort()
        proc = subprocess.Popen(cmd + ["--remote-port", str(port)], stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout_s
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                return traci.connect(port, numRetries=0, proc=proc)
            except (traci.exceptions.FatalTraCIError, traci.exceptions.TraCIException) as exc:
                last_error = exc
                time.sleep(0.02)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
            raise SimulationError(f"SUMO did not accept a TraCI connection within {timeout_s} s")
        last_error = f"SUMO exited with code {proc.returncode} (see its messages above)"
    raise SimulationError(f"could not start SUMO for TraCI: {last_error}")


def _step_vars():
    global _STEP_VARS
    if _STEP_VARS is None:
        import traci.constants as tc

        _STEP_VARS = (
            (tc.VAR_ROAD_ID, tc.VAR_LANEPOSITION, tc.VAR_SPEED, tc.VAR_FUELCONSUMPTION,
             tc.VAR_CO2EMISSION, tc.VAR_ROUTE_INDEX),
            (tc.VAR_COLLIDING_VEHICLES_NUMBER, tc.VAR_TELEPORT_STARTING_VEHICLES_NUMBER,
             tc.VAR_ARRIVED_VEHICLES_NUMBER),
            tc.VAR_LANE_INDEX,
        )
    return _STEP_VARS


class _SumoWorldBase(RingSimulation):
    """Shared implementation; see the module docstring. ``_use_libsumo`` picks the link."""

    name = "sumo-base"
    _use_libsumo = False
    supports_gui = True
    measures_emissions = True
    #: Any number of lanes: the humans change lanes by SUMO's LC2013 (module docstring).
    max_lanes = None
    #: A merge lane (an edge's lane that ends) is not built.
    supports_merge_lane = False

    def __init__(self, scenario: Scenario, batch_size: int = 1, *, gui: bool = False,
                 sumo_args: tuple[str, ...] = ()) -> None:
        self._closed = True  # until fully constructed (close() and __del__ stay safe)
        self._pid = os.getpid()
        self._conns: list = []
        self._tmp: Path | None = None
        super().__init__(scenario, batch_size)
        self.gui = bool(gui)
        self._libsumo = self._use_libsumo and not self.gui
        step_ms = scenario.step_s * 1000.0
        if abs(step_ms - round(step_ms)) > 1e-9 or round(step_ms) < 1:
            raise ValueError(f"step_s={scenario.step_s!r} is invalid for SUMO; allowed: a "
                             "whole number of milliseconds")
        if self.gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise RuntimeError("gui=True (render_mode='human') needs a display, and neither "
                               "$DISPLAY nor $WAYLAND_DISPLAY is set; run without the GUI "
                               "or under a display (e.g. xvfb-run)")
        self.network = build_ring_network(scenario)
        self._offsets = dict(zip(self.network.edge_ids, self.network.edge_offsets_m))
        self._binary = sumo_binary("sumo-gui" if self.gui else "sumo")
        self.sumo_args = tuple(sumo_args)
        if self._libsumo:
            _claim_libsumo(self)
        self._closed = False
        B, N = self.batch_size, self.num_vehicles
        self._tmp = Path(tempfile.mkdtemp(prefix="carp-sumo-"))
        self._conns = [None] * B
        self._ready = np.zeros(B, dtype=bool)  # reset and not failed since
        self._ids = [f"v{i}" for i in range(N)]
        self._x = np.zeros((B, N))
        self._v = np.zeros((B, N))
        self._fuel = np.zeros((B, N))  # mg/s of the last step
        self._co2 = np.zeros((B, N))
        self._sumo_collisions = np.zeros(B, dtype=np.int64)
        # speeds last given to SUMO (NaN: none); setSpeed holds until changed, so only
        # changed speeds are sent (stopped vehicles cost nothing)
        self._commanded = np.full((B, N), np.nan)
        if self.multilane:
            self._lane = np.zeros((B, N), dtype=np.intp)
            self._keep = np.zeros((B, N), dtype=bool)
            #: Lane changes of each ring since its reset.
            self.lane_changes = np.zeros(B, dtype=np.int64)
        self._steps = np.zeros(B, dtype=np.int64)
        self._laps = _ROUTE_REPEATS
        self._label = f"carp-{os.getpid()}-{next(_instance_counter)}"

    # ------------------------------------------------------------------ SUMO plumbing
    def _options(self, route_file: Path) -> list[str]:
        sc = self.scenario
        opts = ["--net-file", str(self.network.net_file), "--route-files", str(route_file),
                "--step-length", repr(sc.step_s), "--begin", "0",
                "--step-method.ballistic", "false", "--time-to-teleport", "-1",
                "--collision.action", "warn", "--collision.mingap-factor", "0",
                "--collision.check-junctions", "true",
                "--emergencydecel.warning-threshold", "1e9", "--seed", "0",
                "--no-step-log", "true", "--duration-log.disable", "true"]
        if self.gui:
            opts += ["--start", "true", "--quit-on-end", "true"]
        return opts + list(self.sumo_args)

    def _vtype(self) -> str:
        """The vehicle type. On several lanes SUMO's car-following model matters for
        LC2013's decisions (the speeds it anticipates in each lane, the gaps it deems
        safe), though never for the motion: it is SUMO's IDM with the humans' IDM
        parameters and desired speed, so LC2013 judges lanes by the model the humans
        drive by (as MOBIL does)."""
        sc, idm = self.scenario, self.scenario.idm
        if not self.multilane:  # as in every release before lanes (bit-identical runs)
            return (f'    <vType id="carp" length="{sc.vehicle_length_m!r}" '
                    f'minGap="{sc.idm.min_gap_m!r}" maxSpeed="{_SUMO_SPEED_CAP_MPS!r}" '
                    f'accel="{sc.ego_max_accel_mps2!r}" decel="{sc.ego_max_decel_mps2!r}" '
                    f'emergencyDecel="{max(9.0, sc.ego_max_decel_mps2)!r}" '
                    f'tau="{sc.ego_safety_tau_s!r}" sigma="0" speedFactor="1" speedDev="0" '
                    f'emissionClass="{EMISSION_CLASS}"/>')
        lc = " ".join(f'{k}="{v!r}"' for k, v in LC2013_PARAMS.items())
        return (f'    <vType id="carp" length="{sc.vehicle_length_m!r}" '
                f'minGap="{idm.min_gap_m!r}" maxSpeed="{_SUMO_SPEED_CAP_MPS!r}" '
                f'desiredMaxSpeed="{idm.desired_speed_mps!r}" carFollowModel="IDM" '
                f'accel="{idm.max_accel_mps2!r}" decel="{idm.comfort_decel_mps2!r}" '
                f'emergencyDecel="{max(9.0, sc.ego_max_decel_mps2)!r}" '
                f'tau="{idm.time_headway_s!r}" delta="{idm.exponent!r}" speedFactor="1" '
                f'speedDev="0" emissionClass="{EMISSION_CLASS}" laneChangeModel="LC2013" '
                f'{lc}/>')

    def _write_routes(self, b: int, positions: np.ndarray, speeds: np.ndarray,
                      lanes: np.ndarray) -> Path:
        net = self.network
        K = len(net.edge_ids)
        lines = ["<routes>", self._vtype()]
        for k in range(K):
            edges = " ".join(net.edge_ids[(k + j) % K] for j in range(K))
            lines.append(f'    <route id="r{k}" edges="{edges}" repeat="{self._laps}"/>')
        starts = np.asarray(net.edge_offsets_m)
        for i, (x, v, lane) in enumerate(zip(positions, speeds, lanes)):
            k = int(np.searchsorted(starts, x, side="right") - 1)
            lane_pos = float(x - starts[k])
            lines.append(f'    <vehicle id="{self._ids[i]}" type="carp" route="r{k}" '
                         f'depart="0" departLane="{int(lane)}" departPos="{lane_pos!r}" '
                         f'departSpeed="{float(v)!r}" insertionChecks="none"/>')
        lines.append("</routes>\n")
        path = self._tmp / f"ring{b}.rou.xml"
        path.write_text("\n".join(lines))
        return path

    def _open(self, b: int, options: list[str]):
        if self._libsumo:
            import libsumo

            libsumo.start([self._binary] + options)
            return libsumo
        return _start_traci([self._binary] + options)

    def _fail(self, b: int, message: str, exc: BaseException | None = None):
        self._ready[b] = False
        if exc is not None:
            # the simulation may be dead after an error: start afresh on the next reset
            self._drop_connection(b)
        raise SimulationError(f"ring {b}: {message}") from exc

    def _drop_connection(self, b: int) -> None:
        conn, self._conns[b] = self._conns[b], None
        if conn is None:
            return
        try:
            conn.close()
        except Exception:  # noqa: BLE001 - already broken
            pass

    def _read_state(self, b: int, conn) -> None:
        vehicle_vars, sim_vars, _ = _step_vars()
        road, lane_pos, speed, fuel, co2, route_index = vehicle_vars
        colliding, teleporting, arrived = sim_vars
        results = conn.vehicle.getAllSubscriptionResults()
        sim = conn.simulation.getSubscriptionResults()
        if sim.get(teleporting, 0):
            self._fail(b, f"{sim[teleporting]} vehicle(s) teleported")
        if sim.get(arrived, 0) or len(results) != self.num_vehicles:
            self._fail(b, f"vehicles left the network ({len(results)} of "
                          f"{self.num_vehicles} remain)")
        offsets = self._offsets
        x, v, f, c = self._x[b], self._v[b], self._fuel[b], self._co2[b]
        if self.multilane:
            lane_index, lanes = _step_vars()[2], self._lane[b]
            before = lanes.copy()
        renew_after = len(self.network.edge_ids) * (self._laps - 1)
        for i, vid in enumerate(self._ids):
            r = results.get(vid)
            if r is None:
                self._fail(b, f"vehicle {vid} left the network")
            edge = r[road]
            if edge not in offsets:
                self._fail(b, f"vehicle {vid} is on {edge!r}, not on the ring")
            x[i] = offsets[edge] + r[lane_pos]
            v[i] = r[speed]
            f[i] = r[fuel]
            c[i] = r[co2]
            if self.multilane:
                lanes[i] = r[lane_index]
            if r[route_index] >= renew_after:
                self._renew_route(b, conn, vid, edge)
        np.mod(x, self.scenario.ring_length_m, out=x)
        self._sumo_collisions[b] = sim.get(colliding, 0)
        if self.multilane:
            self.lane_changes[b] += int((lanes != before).sum())
            moved = self._keep[b] & (lanes != before)
            if moved.any():
                self._fail(b, f"vehicle {int(np.flatnonzero(moved)[0])} changed lanes "
                              "although it keeps its lane (lane-change mode 0)")

    def _renew_route(self, b: int, conn, vid: str, edge: str) -> None:
        """Give a vehicle near the end of its looping route the whole route again."""
        ids = self.network.edge_ids
        k = ids.index(edge)
        ring = [ids[(k + j) % len(ids)] for j in range(len(ids))]
        try:
            conn.vehicle.setRoute(vid, ring * (self._laps + 1))
        except Exception as exc:  # noqa: BLE001 - anything SUMO raises
            self._fail(b, f"SUMO could not renew the route of {vid}: {exc}", exc)

    # ------------------------------------------------------------------ interface
    def reset(self, rings, positions_m, speeds_mps, lanes=None, lane_keeping=None) -> None:
        """Start the rings ``rings`` afresh (SUMO reloads them). On several lanes
        ``lanes`` ``(R, N)`` (default 0) are the vehicles' lanes (SUMO's ``departLane``)
        and the vehicles of ``lane_keeping`` ``(R, N)`` never change lanes."""
        self._check_open()
        rings = np.atleast_1d(np.asarray(rings, dtype=np.intp))
        positions = np.mod(np.asarray(positions_m, dtype=float), self.scenario.ring_length_m)
        speeds = np.asarray(speeds_mps, dtype=float)
        shape = positions.shape
        start_lanes = np.zeros(shape, dtype=np.intp)
        keep = np.ones(shape, dtype=bool)  # one lane: nobody changes lanes
        if self.multilane:
            if lanes is not None:
                start_lanes[...] = lanes
            bad = start_lanes[(start_lanes < 0) | (start_lanes >= self.scenario.num_lanes)]
            if bad.size:
                raise ValueError(f"lanes={sorted(set(bad.tolist()))} (some of them) is "
                                 f"invalid; allowed: ints in [0, {self.scenario.num_lanes})")
            keep[...] = False if lane_keeping is None else lane_keeping
        vehicle_vars, sim_vars, lane_index = _step_vars()
        if self.multilane:
            vehicle_vars = vehicle_vars + (lane_index,)
        for r, b in enumerate(rings):
            self._ready[b] = False
            self._commanded[b] = np.nan
            route_file = self._write_routes(int(b), positions[r], speeds[r], start_lanes[r])
            options = self._options(route_file)
            try:
                if self._conns[b] is None:
                    self._conns[b] = self._open(int(b), options)
                else:
                    self._conns[b].load(options)
                conn = self._conns[b]
                conn.simulationStep()  # inserts the vehicles; they do not move in it
                for vid, keeps in zip(self._ids, keep[r].tolist()):
                    conn.vehicle.setSpeedMode(vid, SPEED_MODE)
                    conn.vehicle.setLaneChangeMode(
                        vid, LANE_CHANGE_MODE if keeps else HUMAN_LANE_CHANGE_MODE)
                    conn.vehicle.subscribe(vid, vehicle_vars)
                conn.simulation.subscribe(sim_vars)
                present = set(conn.vehicle.getIDList())
                inserted = [(conn.vehicle.getRoadID(vid), conn.vehicle.getLanePosition(vid),
                             conn.vehicle.getSpeed(vid), conn.vehicle.getLaneIndex(vid))
                            if vid in present else None for vid in self._ids]
            except Exception as exc:  # noqa: BLE001 - anything SUMO raises
                self._fail(int(b), f"SUMO failed to start the episode: {exc}", exc)
            self._load_inserted(int(b), inserted)
            if not np.allclose(self._x[b], positions[r], rtol=0.0, atol=1e-9):
                self._fail(int(b), "SUMO did not place the vehicles where asked")
            if self.multilane:
                if not np.array_equal(self._lane[b], start_lanes[r]):
                    self._fail(int(b), "SUMO did not place the vehicles in the lanes asked")
                self._keep[b] = keep[r]
                self.lane_changes[b] = 0
            self._ready[b] = True
            self._steps[b] = 0
        self._state_changed()

    def _load_inserted(self, b: int, inserted: list) -> None:
        for i, (vid, state) in enumerate(zip(self._ids, inserted)):
            if state is None or state[0] not in self._offsets:
                self._fail(b, f"SUMO did not insert vehicle {vid} on the ring")
            edge, lane_pos, speed, lane = state
            self._x[b, i] = self._offsets[edge] + lane_pos
            self._v[b, i] = speed
            if self.multilane:
                self._lane[b, i] = lane
        np.mod(self._x[b], self.scenario.ring_length_m, out=self._x[b])
        self._fuel[b] = 0.0
        self._co2[b] = 0.0
        self._sumo_collisions[b] = 0

    def step(self, next_speeds_mps, active=None) -> None:
        self._check_open()
        next_speeds = np.asarray(next_speeds_mps, dtype=float)
        for b in range(self.batch_size):
            if active is not None and not active[b]:
                self._fuel[b] = 0.0
                self._co2[b] = 0.0
                continue
            if not self._ready[b]:
                raise SimulationError(f"ring {b}: step() before a successful reset()")
            conn = self._conns[b]
            target = next_speeds[b]
            changed = np.flatnonzero(target != self._commanded[b])
            self._commanded[b] = np.nan  # unknown until the step succeeded
            try:
                set_speed = conn.vehicle.setSpeed
                ids = self._ids
                for i, value in zip(changed.tolist(), target[changed].tolist()):
                    set_speed(ids[i], value)
                conn.simulationStep()
            except Exception as exc:  # noqa: BLE001 - anything SUMO raises
                self._fail(b, f"SUMO raised during a step: {exc}", exc)
            self._read_state(b, conn)
            self._commanded[b] = target
            self._steps[b] += 1
            error = np.abs(self._v[b] - target).max()
            if not error <= _SPEED_TOLERANCE_MPS:
                i = int(np.abs(self._v[b] - target).argmax())
                self._fail(b, f"SUMO did not apply the commanded speed of vehicle {i} "
                              f"({target[i]!r} m/s commanded, {self._v[b, i]!r} m/s applied)")
        self._state_changed()


    @property
    def sumo_collisions(self) -> np.ndarray:
        """``(B,)``: number of vehicles SUMO reported colliding in the last step."""
        return self._sumo_collisions

    def collisions(self) -> np.ndarray:
        """Gap overlap (as every backend) or a collision detected by SUMO, per ring."""
        return self._cached("collisions", lambda: (self.gaps_m <= 0.0).any(axis=-1)
                            | (self._sumo_collisions > 0))

    def extra_metrics(self) -> dict[str, np.ndarray]:
        """Fuel ``fuel_mg`` and CO2 ``co2_mg`` of each vehicle in the last step ``(B, N)``."""
        dt = self.scenario.step_s
        return {"fuel_mg": self._fuel * dt, "co2_mg": self._co2 * dt}

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"this {self.name} world is closed")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if os.getpid() != self._pid:
            # a copy inherited through fork: the simulations belong to the parent
            return
        for b in range(len(self._conns)):
            self._drop_connection(b)
        if self._libsumo:
            _release_libsumo(self)
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


class SumoRingWorld(_SumoWorldBase):
    """The ring in SUMO through libsumo (``backend="sumo"``); one per process.

    ``gui=True`` shows it in ``sumo-gui`` (needs a display; runs over TraCI).
    ``sumo_args`` are appended to SUMO's command line.
    """

    name = "sumo"
    _use_libsumo = True
    #: libsumo runs one simulation per process, so one ring per world.
    max_batch_size = 1
    batch_limit_note = ("libsumo runs one simulation per process. Use backend='traci' for "
                        "batch_size > 1, or one env per process (vectorization_mode='async')")


class TraciRingWorld(_SumoWorldBase):
    """The ring in SUMO through TraCI (``backend="traci"``): one ``sumo`` process per
    ring, several per process, ``1 <= batch_size <= 16``. Slower than libsumo."""

    name = "traci"
    _use_libsumo = False
    #: One ``sumo`` process per ring: ``evaluate``'s default batch of 100 episodes would
    #: start 100 of them on a small machine, so a world holds at most 16.
    max_batch_size = 16
    batch_limit_note = ("TraCI starts one sumo process per ring; run more rings in several "
                        "worlds (evaluate and the leaderboard batch them for you)")
