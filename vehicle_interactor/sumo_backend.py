"""DUCF's control driven inside SUMO, and SUMO's own junctions on the same demand: the second simulator.

Why: every DUCF figure comes from DUCF's own world (``world.py``). Running the same rule and the same
models in an established microscopic simulator shows which results belong to the controller and which
to DUCF's simplified world (point vehicles, a centre-distance collision test, Eq. 1 kinematics).

Two kinds of run, both on DUCF's geometry (``sumo_network``: one lane per approach, straight through,
lanes 5 m off the axes, conflict points at (±5, ±5)) and DUCF's demand (the world's own
``ArrivalProcess``, the same seeds, so the same arrival times), with SUMO stepping 0.1 s, ballistic:

* :class:`SumoWorld` — DUCF drives. It is a :class:`~vehicle_interactor.world.World` (numpy engine) whose
  kinematics step is SUMO's: arrivals, the entry queue and slot booking, the state every policy sees,
  the rule, the model and the mixing of the driving modes are the world's own code, unchanged. Only
  ``_move`` (Eq. 1) and the collision test are replaced: each controlled vehicle's commanded speed for
  the step (the world's Eq. 1 under the velocity limits) is sent with ``vehicle.setSpeed`` under speed
  mode 32 (SUMO's safe speed, acceleration bounds and right of way all off, so SUMO does not override
  it); SUMO moves every vehicle; positions (from each vehicle's front-bumper x, y), speeds and SUMO's
  own collisions (``--collision.check-junctions``, physical overlap of the vehicle rectangles) are read
  back into the fleet, and the next state is built from them. A vehicle enters SUMO where Eq. 1 puts it
  after its first step; once it passes the last conflict point it leaves DUCF's control and SUMO's car
  following (Krauss) drives it off the exit leg.
* :class:`JunctionWorld` — SUMO drives (Krauss, SUMO's defaults but DUCF's vehicle limits), at one of
  SUMO's junction types (``priority`` with N–S as the major road, ``traffic_light``, ``allway_stop``),
  with no DUCF control: each arrival is handed to SUMO's insertion at the entry at its arrival step.

Both keep DUCF's bookkeeping (a ``Fleet`` per intersection, ``metrics.Tally``) so the metrics are the
world's own functions on SUMO's vehicle states: the vehicle enters the controlled path at 150 m, its
travel time runs from arrival to passing −5 m, jerk from its speed change per step.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from common.config import DUCFConfig, WorldParams
from vehicle_interactor.fleet import Fleet
from vehicle_interactor.metrics import count_entries, jerk_squared
from vehicle_interactor.physics import colliding, kinematics
from vehicle_interactor.rule import earliest_arrival
from vehicle_interactor.sumo_network import DIRECTION, NetworkSpec, build_network, copy_centre, route_id, routes_xml
from vehicle_interactor.world import World

log = logging.getLogger("ducf.sumo")

BACKENDS = ("ducf", "sumo")
SUMO_MODES = ("rule", "model", "model+rule")  # dagger is a training mode: the world's shield statistics, not evaluated here
BASELINE_JUNCTIONS = ("priority", "traffic_light", "allway_stop")
# DUCF's control runs at a `priority` junction: speed mode 32 makes its vehicles ignore the right of way, and
# unlike `unregulated` (SUMO: "collision detection on the intersection is disabled") SUMO checks the junction.
CONTROLLED_JUNCTION = "priority"
LEAD_IN = 10.0  # m of approach edge before DUCF's entry (150 m): room behind an entering vehicle and for SUMO's insertion
SPEED_MODE_DUCF = 32  # all of SUMO's checks off, right of way within the junction disregarded too
SPEED_MODE_SUMO = 31  # SUMO's default: its car-following model drives


def sumo_available() -> bool:
    """libsumo (and netconvert) are installed: ``pip install 'ducf[sumo]'``."""
    import importlib.util

    return importlib.util.find_spec("libsumo") is not None and importlib.util.find_spec("sumo") is not None


def check_backend(backend: str) -> None:
    """For the commands: exit 2 with one line unless `backend` is known and, for sumo, libsumo is installed."""
    from common.runtime import fail

    if backend not in BACKENDS:
        fail(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "sumo" and not sumo_available():
        fail("--backend sumo needs eclipse-sumo and libsumo: pip install 'ducf[sumo]'")


def vehicle_type(world: WorldParams) -> dict[str, str]:
    """DUCF's vehicle in SUMO: 2 m long, SUMO's default 1.8 m wide, DUCF's speed and acceleration limits, and
    Krauss without driver imperfection (sigma 0) or speed factor for the uncontrolled legs and the baselines."""
    return {
        "id": "ducf", "length": f"{world.vehicle_length:g}", "width": "1.8", "minGap": "0.5",
        "maxSpeed": f"{world.v_max:g}", "accel": f"{world.a_max:g}", "decel": f"{-world.a_min:g}",
        "sigma": "0", "speedFactor": "1", "carFollowModel": "Krauss",
    }  # fmt: skip


def network_spec(world: WorldParams, junction_type: str, n_junctions: int) -> NetworkSpec:
    return NetworkSpec(approach_length=world.lane_length + LEAD_IN, lane_offset=world.conflict_offset, speed=world.v_max,
                       junction_type=junction_type, n_junctions=n_junctions)


def sumo_args(net: Path, routes: Path, seed: int, dt: float, insertion_checks: bool = True) -> list[str]:
    """SUMO's options: DUCF's step, ballistic positions (Eq. 1's position update), collisions checked on the
    junction too, counted on physical overlap only (min-gap factor 0) and left in place (action warn), as in
    DUCF's world, where a collided vehicle keeps driving. Without `insertion_checks` SUMO inserts a vehicle
    where it is told even where its own car following would find the gap too short: under DUCF's control the
    world's entry rule has already admitted it."""
    return [
        "-n", str(net), "-r", str(routes), *([] if insertion_checks else ["--insertion-checks", "none"]),
        "--step-length", f"{dt:g}", "--step-method.ballistic", "true", "--seed", str(seed),
        "--collision.check-junctions", "true", "--collision.action", "warn", "--collision.mingap-factor", "0",
        "--time-to-teleport", "-1", "--no-step-log", "true", "--no-warnings", "true",
        "--duration-log.disable", "true", "--xml-validation", "never",
    ]  # fmt: skip


# ----------------------------------------------------------------------------- pure conversions
def positions_from_front(lane: np.ndarray, front_x: np.ndarray, front_y: np.ndarray, centre_x: np.ndarray,
                         centre_y: np.ndarray, length: float) -> np.ndarray:
    """DUCF's position (signed distance of the vehicle's centre to the junction centre along its path) from
    SUMO's position (its front bumper's x, y): the centre is half a length behind the front, and a straight
    path's distance to go is minus the projection on the direction of travel."""
    d = DIRECTION[np.asarray(lane)]
    along = (np.asarray(front_x) - centre_x) * d[..., 0] + (np.asarray(front_y) - centre_y) * d[..., 1]
    return -along + 0.5 * length


def lane_position(position: np.ndarray, approach_length: float, length: float) -> np.ndarray:
    """SUMO's lane position (front bumper, from the approach edge's start) of a vehicle at DUCF `position`."""
    return approach_length - (np.asarray(position) - 0.5 * length)


def free_flow_time(world: WorldParams) -> float:
    """The fastest trip over the controlled path: from v_init at full acceleration to v_max (s). Delay is
    travel time minus this, so no vehicle of either simulator can have a negative one."""
    return float(earliest_arrival(world.road_length, world.v_init, world.a_max, world.v_max))


def delays(records: Sequence[tuple], free_time: float) -> np.ndarray:
    """Delay (s) of every vehicle that completed, from World.vehicle_records-style rows
    (intersection, id, lane, arrival, entry, collided, exit or None)."""
    done = [(r[3], r[6]) for r in records if r[6] is not None]
    if not done:
        return np.zeros(0)
    arrival, exit_ = np.asarray(done, dtype=float).T
    return exit_ - arrival - free_time


# ----------------------------------------------------------------------------- one SUMO instance
class SumoSim:
    """A running SUMO (libsumo, in-process) on DUCF's network with ``n_junctions`` copies of the junction."""

    def __init__(self, world: WorldParams, n_junctions: int, junction_type: str, seed: int, insertion_checks: bool = True):
        import libsumo

        self.sim, self.world_params, self.n = libsumo, world, n_junctions
        self.spec = network_spec(world, junction_type, n_junctions)
        self.centres = np.array([copy_centre(j, n_junctions, self.spec.copy_spacing) for j in range(n_junctions)])
        self._dir = Path(tempfile.mkdtemp(prefix="ducf_sumo_"))
        try:
            net = build_network(self._dir, self.spec)
            routes = self._dir / "ducf.rou.xml"
            routes.write_text("<routes>\n" + "\n".join(routes_xml(vehicle_type(world), n_junctions)) + "\n</routes>\n")
            try:
                libsumo.close()  # libsumo holds one simulation per process: end one left open by a failed run
            except Exception:  # noqa: BLE001 - libsumo raises its own error type when none is running
                pass
            libsumo.start(["sumo", *sumo_args(net, routes, seed, world.dt, insertion_checks)])
        except BaseException:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise
        self.steps = 0
        self.collided_ids: set[str] = set()  # every vehicle SUMO reported in a collision, anywhere in the network
        self.open = True

    def close(self) -> None:
        if self.open:
            self.open = False
            self.sim.close()
            shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "SumoSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add(self, sid: str, j: int, lane: int, position: float, speed: float, controlled: bool) -> None:
        """Insert a vehicle at DUCF `position` on (copy j, lane); it appears there after the next step."""
        pos = float(lane_position(position, self.spec.approach_length, self.world_params.vehicle_length))
        self.sim.vehicle.add(sid, route_id(j, lane), typeID="ducf", depart="now", departLane="0",
                             departPos=repr(pos), departSpeed=repr(float(speed)))  # every digit: SUMO parses doubles
        if controlled:
            self.sim.vehicle.setSpeedMode(sid, SPEED_MODE_DUCF)

    def release(self, sid: str) -> None:
        """Hand a vehicle that left DUCF's control to SUMO's car following (Krauss)."""
        self.sim.vehicle.setSpeedMode(sid, SPEED_MODE_SUMO)
        self.sim.vehicle.setSpeed(sid, -1)

    def step(self) -> set[str]:
        """One SUMO step; returns the ids of the vehicles in a collision during it."""
        self.sim.simulationStep()
        self.steps += 1
        hit = set()
        for c in self.sim.simulation.getCollisions():
            hit.update((c.collider, c.victim))
        self.collided_ids |= hit
        return hit

    def read(self, sids: Sequence[str], j: np.ndarray, lane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """DUCF positions and speeds of `sids` (on copies `j`, DUCF lanes `lane`) as SUMO has them now."""
        v = self.sim.vehicle
        xy = np.array([v.getPosition(s) for s in sids], dtype=float).reshape(-1, 2)
        if (xy < -1e8).any():  # libsumo's INVALID_DOUBLE_VALUE: not in the network (never read it as a position)
            missing = [s for s, p in zip(sids, xy[:, 0]) if p < -1e8]
            raise RuntimeError(f"vehicles {missing} are not in SUMO's network")
        speed = np.array([v.getSpeed(s) for s in sids], dtype=float)
        c = self.centres[j]
        return positions_from_front(lane, xy[:, 0], xy[:, 1], c[:, 0], c[:, 1], self.world_params.vehicle_length), speed

    def present(self) -> set[str]:
        return set(self.sim.vehicle.getIDList())

    def queued(self) -> int:
        """Vehicles handed to SUMO's insertion that it has not been able to insert yet."""
        return int(self.sim.simulation.getMinExpectedNumber() - self.sim.vehicle.getIDCount())


def sumo_id(b: int, vehicle_id: int) -> str:
    return f"{b}.{vehicle_id}"


class _SumoBookkeeping:
    """What both kinds of run share: the SUMO instance, reading it into the fleet, SUMO's collisions."""

    sim: SumoSim
    fleet: Fleet

    def _sync(self, fleet: Fleet, at: tuple[np.ndarray, np.ndarray, np.ndarray], command: np.ndarray | None) -> np.ndarray:
        """Read SUMO's positions and speeds of the vehicles in slots `at` into the fleet, with the effective
        acceleration (Δv/T) and the jerk tally computed as the world computes them; `command` (None: the
        acceleration itself) becomes last_action. Returns SUMO's positions."""
        w = self.world_params
        sids = [sumo_id(b, v) for b, v in zip(at[0], fleet.vehicle_id[at])]
        position, speed = self.sim.read(sids, at[0], at[1])
        acceleration = (speed - fleet.velocity[at]) / w.dt
        fleet.jerk_sq_sum[at] += jerk_squared(acceleration, fleet.acceleration[at], w.dt)
        fleet.position[at], fleet.velocity[at], fleet.acceleration[at] = position, speed, acceleration
        fleet.last_action[at] = acceleration if command is None else command
        fleet.steps[at] += 1
        self.vehicle_steps += len(sids)
        return position

    def _collisions(self, fleet: Fleet) -> np.ndarray:
        """(B, 4, K) bool: the active vehicles SUMO reported in a collision in the step just taken (World's
        collision test, replaced). DUCF's own 2 m centre-distance test on SUMO's positions is kept beside it
        (``ducf_check_collided``)."""
        hit = np.zeros(fleet.active.shape, dtype=bool)
        at = np.nonzero(fleet.active)
        sids = [sumo_id(b, v) for b, v in zip(at[0], fleet.vehicle_id[at])]
        if self._step_hits:
            ids = np.array([s in self._step_hits for s in sids], dtype=bool)
            hit[tuple(a[ids] for a in at)] = True
        check = colliding(fleet, self.world_params)[at]
        self.ducf_check_ids.update(s for s, c in zip(sids, check) if c)
        return hit

    def _collide_and_exit(self, fleet: Fleet, now: float) -> None:
        """World's collisions and exits; the vehicles that leave control then go to SUMO's car following."""
        exiting = fleet.active & (fleet.position < self.world_params.exit_position)
        leaving = [sumo_id(b, v) for b, v in zip(np.nonzero(exiting)[0], fleet.vehicle_id[exiting])]
        World._collide_and_exit(self, fleet, now)
        for sid in leaving:
            self._left_control(sid)

    def _left_control(self, sid: str) -> None:
        pass

    def sumo_metrics(self) -> list[dict]:
        """The world's metrics per intersection, plus SUMO's: ``sumo_collided`` (vehicles SUMO saw in a
        collision anywhere, the exit legs included), ``ducf_check_collided`` (vehicles DUCF's 2 m
        centre-distance test finds on SUMO's positions) and, for DUCF control, ``max_position_error`` (m,
        the largest gap between where Eq. 1 put a vehicle and where SUMO did)."""
        rows = self.metrics()
        for b, row in enumerate(rows):
            prefix = f"{b}."
            row["sumo_collided"] = sum(1 for s in self.sim.collided_ids if s.startswith(prefix))
            row["ducf_check_collided"] = sum(1 for s in self.ducf_check_ids if s.startswith(prefix))
            row["max_position_error"] = float(self.position_error[b])
        return rows

    def close(self) -> None:
        self.sim.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SumoWorld(_SumoBookkeeping, World):
    """A World whose vehicles move in SUMO (see the module docstring). Intersection b is copy b of the
    junction in one SUMO instance, with the arrivals World gives intersection b for the same `seed`.
    Close it (or use it as a context manager): libsumo runs one simulation per process."""

    def __init__(self, config: DUCFConfig, densities: Sequence[float], seed: int | Sequence[int] = 0,
                 capacity: int = 16, record_trajectory: bool = False, sumo_seed: int = 0):
        World.__init__(self, config, densities, seed=seed, capacity=capacity, record_trajectory=record_trajectory,
                       engine="numpy")
        self.sim = SumoSim(self.world_params, self.batch, CONTROLLED_JUNCTION, sumo_seed, insertion_checks=False)
        self.in_sumo: set[str] = set()
        self._step_hits: set[str] = set()
        self.ducf_check_ids: set[str] = set()
        self.position_error = np.zeros(self.batch)

    def step(self, mode: str = "rule", model=None, want_experience: bool = False, model_share: float = 1.0):
        out = super().step(mode, model, want_experience, model_share)
        if self.sim.steps < self.step_index:  # no vehicle under control: SUMO still moves those that left it
            self._step_hits = self.sim.step()
        return out

    def _move(self, fleet: Fleet, executed: np.ndarray) -> None:
        """Eq. 1's step, executed by SUMO: the speed Eq. 1 gives each controlled vehicle (its action clipped to
        [a_min, a_max], the speed to [v_min, v_max]) is set for the step; a vehicle that entered this step is
        inserted where Eq. 1 puts it after the step. Then SUMO steps and the fleet reads SUMO's state."""
        w, active = self.world_params, fleet.active
        action = np.zeros(active.shape)
        action[active] = executed
        position, velocity, _, command = kinematics(fleet.position, fleet.velocity, action, w)
        at = np.nonzero(active)
        for b, lane, vid, p, v in zip(at[0], at[1], fleet.vehicle_id[at], position[at], velocity[at]):
            sid = sumo_id(b, vid)
            if sid in self.in_sumo:
                self.sim.sim.vehicle.setSpeed(sid, float(v))
            else:
                self.sim.add(sid, int(b), int(lane), float(p), float(v), controlled=True)
                self.in_sumo.add(sid)
        self._step_hits = self.sim.step()
        got = self._sync(fleet, at, command[at])
        if got.size:
            np.maximum.at(self.position_error, at[0], np.abs(got - position[at]))

    def _left_control(self, sid: str) -> None:
        self.sim.release(sid)
        self.in_sumo.discard(sid)


class JunctionWorld(_SumoBookkeeping, World):
    """SUMO's own junction (`junction_type`), Krauss car following, no DUCF control, on DUCF's demand.

    World supplies the arrivals (the same seeds give the same arrival times as DUCF's world), the fleet and
    the tally; SUMO decides when a vehicle can enter and how it drives. ``waiting`` counts arrivals SUMO has
    not inserted yet."""

    def __init__(self, config: DUCFConfig, densities: Sequence[float], junction_type: str, seed: int | Sequence[int] = 0,
                 capacity: int = 16, record_trajectory: bool = False, sumo_seed: int = 0):
        if junction_type not in BASELINE_JUNCTIONS:
            raise ValueError(f"unknown junction {junction_type!r}; expected one of {', '.join(BASELINE_JUNCTIONS)}")
        World.__init__(self, config, densities, seed=seed, capacity=capacity, record_trajectory=record_trajectory,
                       engine="numpy")
        self.junction_type = junction_type
        self.sim = SumoSim(self.world_params, self.batch, junction_type, sumo_seed)
        self._step_hits: set[str] = set()
        self.ducf_check_ids: set[str] = set()
        self.position_error = np.zeros(self.batch)
        self.pending: dict[str, tuple[int, int, int, float]] = {}  # handed to SUMO, not yet inserted: b, lane, id, arrival

    def step(self, mode: str = "rule", model=None, want_experience: bool = False, model_share: float = 1.0):
        """One step of SUMO's own control; `mode` and `model` are ignored (there is no DUCF policy)."""
        w, now = self.world_params, self.time
        bs, ls, ts = self.arrivals.due(now)
        for b, lane, t in zip(bs, ls, ts):
            vid = int(self.next_id[b])
            self.next_id[b] += 1
            sid = sumo_id(b, vid)
            self.sim.add(sid, int(b), int(lane), w.lane_length, w.v_init, controlled=False)
            self.pending[sid] = (int(b), int(lane), vid, float(t))
        self._step_hits = self.sim.step()
        self.step_index += 1
        fleet, at = self.fleet, np.nonzero(self.fleet.active)
        if at[0].size:
            self._sync(fleet, at, None)
            self._collide_and_exit(fleet, self.time)
        self._enter_inserted(self.time)
        return None

    def _enter_inserted(self, now: float) -> None:
        """Vehicles SUMO inserted in the step just taken join the fleet as they are now (at the entry, 150 m,
        at v_init; acceleration 0 before entry, as in DUCF); from the next step on they are measured."""
        if not self.pending:
            return
        present = self.sim.present()
        for sid in [s for s in self.pending if s in present]:
            b, lane, vid, arrival = self.pending.pop(sid)
            free = ~self.fleet.active[b, lane]
            if not free.any():
                self.fleet = self.fleet.grown(2 * self.fleet.capacity)
                free = ~self.fleet.active[b, lane]
            at = (b, lane, int(np.argmax(free)))
            position, speed = self.sim.read([sid], np.array([b]), np.array([lane]))
            for name, value in (("active", True), ("position", position[0]), ("velocity", speed[0]),
                                ("acceleration", 0.0), ("last_action", 0.0), ("vehicle_id", vid), ("arrival_time", arrival),
                                ("entry_time", now), ("steps", 0), ("jerk_sq_sum", 0.0), ("collided", False),
                                ("plan_time", np.nan)):
                getattr(self.fleet, name)[at] = value
            count_entries(self.tally, np.bincount([b], minlength=self.batch))

    def metrics(self) -> list[dict]:
        rows = World.metrics(self)
        waiting = np.bincount([v[0] for v in self.pending.values()], minlength=self.batch) if self.pending else np.zeros(self.batch)
        for b, row in enumerate(rows):
            row["waiting"] = int(waiting[b])
        return rows


def run_sumo(config: DUCFConfig, densities: Sequence[float], seeds: Sequence[int], seconds: float, mode: str = "rule",
             model=None, junction: str | None = None) -> tuple[list[dict], list[np.ndarray]]:
    """One SUMO run of intersections at `densities` with world seeds `seeds` (one each): DUCF's control in
    `mode` (`junction` None) or SUMO's own `junction`. Returns the metrics per intersection (with ``mean_delay``)
    and every completed vehicle's delay per intersection (a list of arrays)."""
    if junction is None and mode not in SUMO_MODES:
        raise ValueError(f"mode must be one of {', '.join(SUMO_MODES)} in SUMO, got {mode!r}")
    if junction is None:
        world = SumoWorld(config, densities, seed=list(seeds), record_trajectory=True)
    else:
        world = JunctionWorld(config, densities, junction, seed=list(seeds), record_trajectory=True)
    with world:
        world.run(seconds, mode=mode, model=model)
        rows = world.sumo_metrics()
        records = world.vehicle_records()
    log.debug("sumo run: %s at %s veh/lane/h, seeds %s, %g s: collided %s", junction or mode, list(densities), list(seeds),
              seconds, [r["collided"] for r in rows])
    return with_delays(rows, records, free_flow_time(config.world))


def with_delays(rows: list[dict], records: Sequence[tuple], free_time: float) -> tuple[list[dict], list[np.ndarray]]:
    """Add ``mean_delay`` to each intersection's row; also return the delays themselves, per intersection."""
    per = []
    for b, row in enumerate(rows):
        d = delays([r for r in records if r[0] == b], free_time)
        row["mean_delay"] = float(d.mean()) if d.size else 0.0
        per.append(d)
    return rows, per
