"""Episodes: a lot, its parked cars, the ego and the other agents with their plans, simulated and
cut into :class:`~pdpp_ros.schema.Sample` s with counterfactual ego goals.

All random draws happen while the episode is built (one generator per episode, seeded by
``(seed, episode)``); the world itself is deterministic, so re-simulating a branch with another
ego goal changes nothing but the ego's plan and what reacts to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pdpp_ros.schema import (
    AgentClass,
    AgentTracks,
    DataConfig,
    MapPolylines,
    Sample,
    TiledMap,
    WorldFrame,
    build_sample,
)
from pdpp_ros.sim.layout import LanePosition, Lot, generate_lot, load_dlp_lot, lot_map, route
from pdpp_ros.sim.motion import (
    Path,
    PathBuilder,
    PathGeometry,
    add_route,
    lane_start,
    plan_from_spot,
    plan_to_exit,
    plan_to_spot,
)
from pdpp_ros.sim.world import AgentSpec, Kinematics, Recording, World, WorldState

EGO_ID = 0


@dataclass
class SimConfig:
    """Traffic and sampling of simulated episodes."""

    sim_dt: float = 0.4  # s per world step for data sets (the bag stream uses 1 / rate)
    max_episode_s: float = 70.0
    occupancy: tuple[float, float] = (0.35, 0.9)  # share of spots taken by parked cars
    arrivals_per_min: tuple[float, float] = (3.0, 9.0)  # vehicles entering the lot
    initial_movers: tuple[int, int] = (2, 6)  # vehicles already driving at t = 0
    leavers: float = 3.0  # mean number of parked cars that leave during an episode
    pedestrians: float = 5.0  # mean number of pedestrians
    cyclists: float = 0.4  # mean number of cyclists
    follower_share: float = 0.7  # chance of a vehicle entering/driving right behind the ego
    ego_interactions: float = 3.0  # mean number of cars backing out / people crossing on the ego's route
    truck_share: float = 0.06
    reverse_park_share: float = 0.3
    ego_modes: tuple[float, float, float] = (0.55, 0.3, 0.15)  # park, leave, cruise
    sample_stride: int = 1  # model steps between samples cut from one episode
    cf_batch: int = 8  # samples whose counterfactual branches are simulated together
    min_ego_speed: float = 0.5  # m/s at the current step (the ego is a moving vehicle)
    cf_radius_m: float = 40.0  # alternative goal spots within this distance of the ego
    exit_goal_share: float = 0.5  # chance that the exit is one of the alternative goals
    kinematics: Kinematics = field(default_factory=Kinematics)
    geometry: PathGeometry = field(default_factory=PathGeometry)


_DLP_CACHE: dict[str, Lot] = {}


def get_lot(dlp_map: str | None, rng: np.random.Generator) -> Lot:
    """The real DLP lot (cached per process) or a freshly generated one."""
    if dlp_map is None:
        return generate_lot(rng)
    key = str(dlp_map)
    if key not in _DLP_CACHE:
        _DLP_CACHE[key] = load_dlp_lot(key)
    return _DLP_CACHE[key]


@dataclass
class Episode:
    """A built episode: the lot, the static map, the agents, and what the ego's goal is."""

    lot: Lot
    world_map: MapPolylines
    specs: list[AgentSpec]
    free_spots: np.ndarray  # (S,) bool: spots nobody parks in or targets
    ego_goal: tuple[str, int]  # ("spot", index) or ("exit", -1)
    duration: float
    parked: np.ndarray = field(
        default_factory=lambda: np.zeros((0, 5))
    )  # static cars: x, y, yaw, length, width


def _size(rng: np.random.Generator, cls: AgentClass) -> tuple[float, float, float]:
    """length, width, max speed of a new agent."""
    if cls == AgentClass.TRUCK_BUS:
        return rng.uniform(6.5, 8.0), rng.uniform(2.3, 2.5), rng.uniform(2.2, 3.0)
    if cls == AgentClass.CYCLIST:
        return rng.uniform(1.7, 1.9), rng.uniform(0.6, 0.7), rng.uniform(3.0, 4.5)
    if cls == AgentClass.PEDESTRIAN:
        return 0.5, 0.5, rng.uniform(1.0, 1.5)
    return rng.uniform(4.2, 5.0), rng.uniform(1.75, 2.0), rng.uniform(2.5, 4.0)


class _Planner:
    """Builds agents' paths on one lot."""

    def __init__(self, lot: Lot, geo: PathGeometry) -> None:
        self.lot = lot
        self.geo = geo
        ea = lot.aisles[lot.exit_aisle]
        self.enter = LanePosition(lot.exit_aisle, lot.exit_x, 1 if lot.exit_x < ea.length / 2 else -1)
        self.ped_offset = min(a.half_width for a in lot.aisles) - 0.45

    def to_spot(self, start: LanePosition, spot: int, reverse: bool) -> Path | None:
        b = PathBuilder()
        lane_start(self.lot, self.geo, b, start)
        if not plan_to_spot(self.lot, self.geo, b, start, spot, reverse):
            return None
        return b.build()

    def to_exit(self, start: LanePosition, via: tuple[int, float] | None = None) -> Path | None:
        b = PathBuilder()
        lane_start(self.lot, self.geo, b, start)
        if via is not None:
            found = route(self.lot, start, via[0], via[1], corner_room=self.geo.corner_radius + 0.5)
            if found is None:
                return None
            add_route(b, self.lot, found[0], self.geo.lane_offset, self.geo.corner_radius)
            start = LanePosition(via[0], via[1], found[1])
        if not plan_to_exit(self.lot, self.geo, b, start):
            return None
        return b.build()

    def leave(self, spot: int, heading: np.ndarray, target_spot: int | None, reverse: bool) -> Path | None:
        b = PathBuilder()

        def then(builder: PathBuilder, start: LanePosition) -> bool:
            if target_spot is None:
                return plan_to_exit(self.lot, self.geo, builder, start)
            return plan_to_spot(self.lot, self.geo, builder, start, target_spot, reverse)

        if not plan_from_spot(self.lot, self.geo, b, spot, heading, then):
            return None
        return b.build()

    def spot_edge(self, spot: int, inset: float = 0.3) -> tuple[int, float, int, np.ndarray]:
        a = self.lot.aisles[int(self.lot.spot_aisle[spot])]
        side = int(self.lot.spot_side[spot])
        x = float(self.lot.spot_x[spot]) + 0.9  # beside the car's corner, not through it
        return int(self.lot.spot_aisle[spot]), x, side, a.point(x, side * (a.half_width + inset))

    def ped_walk(self, start_spot: int | None, end_spot: int | None, rng: np.random.Generator) -> Path | None:
        """A pedestrian from a car (or the entrance) to the entrance (or a car), on the aisle edges."""
        lot, off = self.lot, self.ped_offset
        b = PathBuilder()
        if start_spot is not None:
            aisle_id, x, _, edge = self.spot_edge(start_spot)
            a = lot.aisles[aisle_id]
            d = 1 if rng.random() < 0.5 else -1
            x1 = float(np.clip(x + d * 2.5, 0.5, a.length - 0.5))
            start = LanePosition(aisle_id, x1, d)
            b.add(np.stack([edge, a.point(x1, -off, d)]), 1)
        else:
            start = self.enter
            a = lot.aisles[start.aisle]
            b.add(a.point(start.x, -off, start.direction)[None], 1)
        if end_spot is None:
            found = route(lot, start, lot.exit_aisle, lot.exit_x, turn_room=1.5)
        else:
            aisle_id, x, _, _ = self.spot_edge(end_spot)
            found = route(lot, start, aisle_id, x, turn_room=1.5)
        if found is None:
            return None
        add_route(b, lot, found[0], off, self.geo.ped_corner_radius)
        if end_spot is not None:
            b.add(np.stack([b.last, self.spot_edge(end_spot)[3]]), 1)
        return b.build()

    def ped_cross(self, spot: int, rng: np.random.Generator) -> Path | None:
        """A pedestrian crossing the aisle in front of ``spot`` to the row opposite."""
        aisle_id, x, side, edge = self.spot_edge(spot)
        a = self.lot.aisles[aisle_id]
        x2 = float(np.clip(x + rng.uniform(-6, 6), 0.5, a.length - 0.5))
        far = a.point(x2, -side * (a.half_width + 0.3))
        b = PathBuilder()
        b.add(np.stack([edge, far]), 1)
        return b.build()

    def random_lane(self, rng: np.random.Generator) -> LanePosition:
        choices = [k for k in range(len(self.lot.aisles)) if k != self.lot.exit_aisle]
        k = int(rng.choice(choices))
        a = self.lot.aisles[k]
        return LanePosition(
            k, float(rng.uniform(3.0, max(a.length - 3.0, 3.5))), 1 if rng.random() < 0.5 else -1
        )


def build_episode(
    seed: int, episode: int, dlp_map: str | None, sim: SimConfig, duration: float | None = None
) -> Episode | None:
    """Draw one episode (None when its ego gets no feasible plan)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, episode]))
    lot = get_lot(dlp_map, rng)
    planner = _Planner(lot, sim.geometry)
    n_spots = lot.num_spots
    occupied = rng.random(n_spots) < rng.uniform(*sim.occupancy)
    parked_yaw = lot.spot_yaw + np.where(rng.random(n_spots) < 0.3, np.pi, 0.0)  # some parked nose out
    parked_size = np.stack([rng.uniform(4.2, 5.0, n_spots), rng.uniform(1.75, 1.95, n_spots)], 1)
    parked_size[:, 0] = np.minimum(parked_size[:, 0], lot.spot_size[:, 0] - 0.6)
    reserved = np.zeros(n_spots, bool)  # targeted by somebody, or a car that moves
    specs: list[AgentSpec] = []
    next_id = [1]

    def free_spot(near: np.ndarray | None = None) -> int | None:
        pool = np.flatnonzero(~occupied & ~reserved)
        if len(pool) == 0:
            return None
        if near is not None and rng.random() < 0.6:
            d = np.hypot(*(lot.spot_center[pool] - near).T)
            pool = pool[np.argsort(d)[: max(8, len(pool) // 6)]]
        return int(rng.choice(pool))

    def taken_spot() -> int | None:
        pool = np.flatnonzero(occupied & ~reserved)
        return int(rng.choice(pool)) if len(pool) else None

    # --- the ego -----------------------------------------------------------------------------
    mode = int(rng.choice(3, p=np.asarray(sim.ego_modes) / sum(sim.ego_modes)))
    ego_path, ego_goal, ego_hold, ego_spot_from = None, ("exit", -1), 0.0, None
    ego_start: LanePosition | None = None
    ego_len, ego_wid, ego_vmax = _size(rng, AgentClass.CAR)
    for _ in range(6):
        if mode == 0:
            spot = free_spot()
            if spot is None:
                break
            start = planner.enter if rng.random() < 0.5 else planner.random_lane(rng)
            ego_path = planner.to_spot(start, spot, rng.random() < sim.reverse_park_share)
            ego_goal = ("spot", spot)
            ego_start = start
        elif mode == 1:
            spot_from = taken_spot()
            if spot_from is None:
                break
            target = free_spot(lot.spot_center[spot_from]) if rng.random() < 0.3 else None
            heading = np.array([np.cos(parked_yaw[spot_from]), np.sin(parked_yaw[spot_from])])
            ego_path = planner.leave(spot_from, heading, target, rng.random() < sim.reverse_park_share)
            ego_goal = ("spot", target) if target is not None else ("exit", -1)
            ego_hold = float(rng.uniform(0.0, 1.5))
            ego_spot_from = spot_from
            ego_start = None
        else:
            start = planner.enter if rng.random() < 0.4 else planner.random_lane(rng)
            via = planner.random_lane(rng)
            ego_path = planner.to_exit(start, via=(via.aisle, via.x))
            ego_goal = ("exit", -1)
            ego_start = start
        if ego_path is not None:
            break
    if ego_path is None:
        return None
    if ego_goal[0] == "spot":
        reserved[ego_goal[1]] = True
    if ego_spot_from is not None:
        reserved[ego_spot_from] = True
        occupied[ego_spot_from] = False
    ego_start_speed = 0.0 if mode == 1 else float(min(ego_vmax, 2.5))
    specs.append(
        AgentSpec(
            EGO_ID,
            int(AgentClass.CAR),
            ego_len,
            ego_wid,
            ego_vmax,
            ego_path,
            0.0,
            ego_hold,
            False,
            False,
            0.0,
            ego_start_speed,
        )
    )
    if duration is None:
        duration = float(min(sim.max_episode_s, ego_path.length / 2.0 + ego_hold + 12.0))

    def add(
        cls: AgentClass,
        path: Path | None,
        appear: float = 0.0,
        hold: float = 0.0,
        vanish: bool = True,
        start_speed: float = 0.0,
        size=None,
    ) -> None:
        if path is None:
            return
        length, width, vmax = size if size is not None else _size(rng, cls)
        specs.append(
            AgentSpec(
                next_id[0],
                int(cls),
                length,
                width,
                vmax,
                path,
                appear,
                hold,
                vanish,
                cls == AgentClass.PEDESTRIAN,
                0.0,
                start_speed,
            )
        )
        next_id[0] += 1

    def vehicle_class() -> AgentClass:
        return AgentClass.TRUCK_BUS if rng.random() < sim.truck_share else AgentClass.CAR

    # --- a vehicle following the ego (it reacts to how the ego slows, turns or stops) --------
    if ego_start is not None and rng.random() < sim.follower_share:
        ea = lot.aisles[ego_start.aisle]
        cls = vehicle_class()
        if ego_start is planner.enter:
            start, appear = planner.enter, float(rng.uniform(2.5, 5.0))
        else:
            back = ego_start.x - ego_start.direction * float(rng.uniform(9.0, 15.0))
            start, appear = LanePosition(ego_start.aisle, back, ego_start.direction), 0.0
        if 0.0 <= start.x <= ea.length:
            spot = free_spot(ego_path.xy[-1]) if rng.random() < 0.6 else None
            if spot is not None:
                path = planner.to_spot(start, spot, rng.random() < sim.reverse_park_share)
                if path is not None:
                    reserved[spot] = True
                add(cls, path, appear=appear, vanish=False, start_speed=2.0)
            else:
                via = planner.random_lane(rng)
                add(cls, planner.to_exit(start, via=(via.aisle, via.x)), appear=appear, start_speed=2.0)

    # --- vehicles already driving, arriving and leaving ---------------------------------------
    n_movers = int(rng.integers(sim.initial_movers[0], sim.initial_movers[1] + 1))
    for _ in range(n_movers):
        start = planner.random_lane(rng)
        here = lot.aisles[start.aisle].point(start.x)
        others = [sp.path.xy[0] for sp in specs if sp.appear_at <= 0.0 and not sp.is_pedestrian]
        if min((np.hypot(*(here - p)) for p in others), default=np.inf) < 12.0:
            continue  # keep clear of the vehicles already there
        cls = vehicle_class()
        if rng.random() < 0.6 and cls == AgentClass.CAR:
            spot = free_spot(lot.aisles[start.aisle].point(start.x))
            if spot is None:
                continue
            path = planner.to_spot(start, spot, rng.random() < sim.reverse_park_share)
            if path is not None:
                reserved[spot] = True
            add(cls, path, vanish=False, start_speed=2.0)
        else:
            via = planner.random_lane(rng)
            add(cls, planner.to_exit(start, via=(via.aisle, via.x)), start_speed=2.0)
    rate = rng.uniform(*sim.arrivals_per_min) / 60.0
    t = float(rng.exponential(1 / rate))
    while t < duration:
        cls = vehicle_class()
        if rng.random() < 0.7 and cls == AgentClass.CAR:
            spot = free_spot()
            if spot is not None:
                path = planner.to_spot(planner.enter, spot, rng.random() < sim.reverse_park_share)
                if path is not None:
                    reserved[spot] = True
                add(cls, path, appear=t, vanish=False, start_speed=2.0)
        else:
            via = planner.random_lane(rng)
            add(cls, planner.to_exit(planner.enter, via=(via.aisle, via.x)), appear=t, start_speed=2.0)
        t += float(rng.exponential(1 / rate))
    for _ in range(int(rng.poisson(sim.leavers))):
        spot = taken_spot()
        if spot is None:
            break
        heading = np.array([np.cos(parked_yaw[spot]), np.sin(parked_yaw[spot])])
        path = planner.leave(spot, heading, None, False)
        if path is None:
            continue
        reserved[spot] = True
        occupied[spot] = False
        size = (float(parked_size[spot, 0]), float(parked_size[spot, 1]), float(rng.uniform(2.5, 4.0)))
        add(AgentClass.CAR, path, hold=float(rng.uniform(0.0, duration)), size=size)
    for _ in range(int(rng.poisson(sim.cyclists))):
        start = planner.enter if rng.random() < 0.5 else planner.random_lane(rng)
        via = planner.random_lane(rng)
        appear = float(rng.uniform(0, duration * 0.7)) if start is planner.enter else 0.0
        add(
            AgentClass.CYCLIST, planner.to_exit(start, via=(via.aisle, via.x)), appear=appear, start_speed=2.0
        )
    # --- interactions seeded along the ego's route --------------------------------------------
    # Parked cars that back out, and pedestrians that cross, near where the ego will pass and at
    # about the time it passes; whether they yield, wait or go depends on the ego.
    for _ in range(int(rng.poisson(sim.ego_interactions))):
        s_k = float(rng.uniform(5.0, max(ego_path.length - 2.0, 6.0)))
        idx = min(int(np.searchsorted(ego_path.s, s_k)), len(ego_path.s) - 1)
        aisle = int(ego_path.lane_aisle[idx])
        if aisle < 0:
            continue
        x_k = lot.aisles[aisle].along(ego_path.xy[idx])
        t_k = ego_hold + s_k / 2.5  # rough time the ego passes there
        near = np.flatnonzero(
            (lot.spot_aisle == aisle) & (np.abs(lot.spot_x - x_k) < 10.0) & occupied & ~reserved
        )
        if len(near) == 0:
            continue
        spot = int(rng.choice(near))
        if rng.random() < 0.55:
            heading = np.array([np.cos(parked_yaw[spot]), np.sin(parked_yaw[spot])])
            path = planner.leave(spot, heading, None, False)
            if path is None:
                continue
            reserved[spot] = True
            occupied[spot] = False
            size = (float(parked_size[spot, 0]), float(parked_size[spot, 1]), float(rng.uniform(2.5, 4.0)))
            add(AgentClass.CAR, path, hold=max(0.0, t_k - float(rng.uniform(0.0, 4.0))), size=size)
        else:
            path = planner.ped_cross(spot, rng)
            appear = max(0.0, t_k - float(rng.uniform(1.0, 5.0)))
            add(AgentClass.PEDESTRIAN, path, appear=appear, start_speed=1.0)
    # --- pedestrians ---------------------------------------------------------------------------
    taken = np.flatnonzero(occupied)
    for _ in range(int(rng.poisson(sim.pedestrians))):
        if len(taken) == 0:
            break
        kind = rng.random()
        appear = 0.0 if rng.random() < 0.4 else float(rng.uniform(0, duration * 0.8))
        spot = int(rng.choice(taken))
        if kind < 0.4:
            path = planner.ped_walk(spot, None, rng)
        elif kind < 0.7:
            path = planner.ped_walk(None, spot, rng)
        else:
            path = planner.ped_cross(spot, rng)
        add(AgentClass.PEDESTRIAN, path, appear=appear, start_speed=1.0)

    world_map = lot_map(lot, lot.spot_center[occupied], parked_yaw[occupied], parked_size[occupied])
    parked = np.column_stack([lot.spot_center[occupied], parked_yaw[occupied], parked_size[occupied]])
    return Episode(lot, world_map, specs, ~occupied & ~reserved, ego_goal, duration, parked)


# ----------------------------------------------------------------------------------------------
# Simulating and cutting samples


def _ego_lane(world: World, lot: Lot) -> LanePosition | None:
    """Where the ego is on a straight lane part of its path (None during turns and manoeuvres)."""
    path = world.paths[0]
    s = float(world.state.s[0])
    if s >= path.length - 1e-6:
        return None
    idx = int(np.clip(np.searchsorted(path.s, s, side="right") - 1, 0, len(path.s) - 1))
    aisle = int(path.lane_aisle[idx])
    if aisle < 0 or (idx + 1 < len(path.s) and path.lane_aisle[idx + 1] != aisle):
        return None
    x, y, *_ = world._eval(np.array([0]), np.array([s]))
    lot_aisle = lot.aisles[aisle]
    return LanePosition(aisle, lot_aisle.along(np.array([x[0], y[0]])), int(path.lane_dir[idx]))


def _tracks(world: World, xy, yaw, vel, mask, current: int) -> AgentTracks:
    sizes = np.stack([world.length, world.width], 1)
    return AgentTracks(world.ids, world.cls, sizes, xy, yaw, vel, mask, current)


@dataclass
class EpisodeRun:
    """A simulated episode: its world after the run, the recording on the model's time grid, and
    the world states at the times a sample can be cut (with the ego's lane there)."""

    episode: Episode
    world: World
    recording: Recording
    substeps: int
    snapshots: dict[int, WorldState]
    lanes: dict[int, LanePosition]


def run_episode(
    seed: int,
    episode: int,
    dlp_map: str | None = None,
    sim: SimConfig | None = None,
    config: DataConfig | None = None,
) -> EpisodeRun | None:
    """Build and simulate episode ``episode`` of ``seed``, recording every ``config.dt``."""
    sim = sim or SimConfig()
    config = config or DataConfig()
    ep = build_episode(seed, episode, dlp_map, sim)
    if ep is None:
        return None
    substeps = max(int(round(config.dt / sim.sim_dt)), 1)
    world = World(ep.specs, config.dt / substeps, sim.kinematics)
    tp, tf = config.past_steps, config.future_steps
    n_rec = int(ep.duration / config.dt) + 1
    observations = []
    snapshots: dict[int, WorldState] = {}
    lanes: dict[int, LanePosition] = {}
    for c in range(n_rec):
        if c >= tp - 1 and (c - (tp - 1)) % sim.sample_stride == 0 and c + tf < n_rec:
            lane = _ego_lane(world, ep.lot)
            if lane is not None and world.state.v[0] >= sim.min_ego_speed and world.present()[0]:
                snapshots[c] = world.state.copy()
                lanes[c] = lane
        observations.append(world.observe())
        for _ in range(substeps):
            world.step()
    return EpisodeRun(ep, world, Recording.stack(observations), substeps, snapshots, lanes)


def episode_samples(
    seed: int,
    episode: int,
    counterfactuals: int,
    dlp_map: str | None,
    config: DataConfig,
    sim: SimConfig | None = None,
    stats: dict | None = None,
) -> list[Sample]:
    """Simulate one episode and cut its samples (each with up to ``counterfactuals`` alternative
    ego goals and every agent's future under them)."""
    sim = sim or SimConfig()
    run = run_episode(seed, episode, dlp_map, sim, config)
    if run is None:
        return []
    ep, world, rec, snapshots, lanes = run.episode, run.world, run.recording, run.snapshots, run.lanes
    substeps = run.substeps
    tp, tf = config.past_steps, config.future_steps
    tiles = TiledMap.cut(ep.world_map, config)
    source = "sim-dlp" if dlp_map else "sim"
    n = world.num_agents
    # 1. Which times make samples, and the alternative goals of each.
    jobs: list[tuple[int, AgentTracks, list[tuple[np.ndarray, Path]]]] = []
    for c, snap in snapshots.items():
        sl = slice(c - tp + 1, c + tf + 1)
        tracks = _tracks(world, rec.xy[:, sl], rec.yaw[:, sl], rec.velocity[:, sl], rec.mask[:, sl], tp - 1)
        if not tracks.mask[0].all():
            continue
        alternatives: list[tuple[np.ndarray, Path]] = []
        if counterfactuals > 0:
            rng = np.random.default_rng(np.random.SeedSequence([seed, episode, c]))
            alternatives = _alternative_goals(
                ep, world.paths[0], float(snap.s[0]), lanes[c], rec.xy[0, c], counterfactuals, sim, rng
            )
            if not alternatives:
                continue  # counterfactuals were asked for: keep only samples that have some
        jobs.append((c, tracks, alternatives))
    # 2. Re-simulate every alternative of several samples at once, as independent copies of the
    # scene (each from its own state and time), then cut the samples.
    samples = []
    for chunk_start in range(0, len(jobs), sim.cf_batch):
        chunk = jobs[chunk_start : chunk_start + sim.cf_batch]
        items = [(snapshots[c], [path for _, path in alts]) for c, _, alts in chunk if alts]
        cf = Recording.stack(world.batch(items).run(tf * substeps, substeps)[1:]) if items else None
        block = 0
        for c, tracks, alternatives in chunk:
            goals, cf_tracks = [], []
            for goal_xy, _ in alternatives:
                rows = slice(block * n, (block + 1) * n)
                block += 1
                xy = np.concatenate([tracks.xy[:, :tp], cf.xy[rows]], 1)
                yaw = np.concatenate([tracks.yaw[:, :tp], cf.yaw[rows]], 1)
                vel = np.concatenate([tracks.velocity[:, :tp], cf.velocity[rows]], 1)
                mask = np.concatenate([tracks.mask[:, :tp], cf.mask[rows]], 1)
                cf_tracks.append(_tracks(world, xy, yaw, vel, mask, tp - 1))
                goals.append(goal_xy)
            sample = build_sample(
                tracks,
                0,
                tiles,
                config,
                source=source,
                scene_id=f"{source}-{seed}-{episode}",
                time=float(rec.t[c]),
                cf_goals_world=np.array(goals) if goals else None,
                cf_tracks=cf_tracks or None,
            )
            samples.append(sample)
            if stats is not None and len(goals):
                stats["reacting"] = stats.get("reacting", 0) + int(_reacts(sample))
    return samples


def _reacts(sample: Sample, threshold: float = 0.2) -> bool:
    """Whether some other agent's future differs by more than ``threshold`` m between the factual
    and a counterfactual ego goal."""
    if sample.cf_goals.shape[0] == 0 or sample.num_agents < 2:
        return False
    both = sample.cf_future_mask[:, 1:] & sample.future_mask[None, 1:]
    delta = sample.cf_future[:, 1:, :, :2] - sample.future[None, 1:, :, :2]  # (K, N-1, T_f, 2)
    diff = np.hypot(delta[..., 0], delta[..., 1])
    return bool((np.where(both, diff, 0.0) > threshold).any())


def _divergence(factual: Path, s0: float, other: Path, reach: float) -> float:
    """Arc length after which ``other`` (from its start) leaves ``factual`` (from ``s0``) by > 0.75 m."""
    d = np.arange(0.0, reach, 1.0)
    fx = np.interp(s0 + d, factual.s, factual.xy[:, 0])
    fy = np.interp(s0 + d, factual.s, factual.xy[:, 1])
    ox = np.interp(d, other.s, other.xy[:, 0])
    oy = np.interp(d, other.s, other.xy[:, 1])
    apart = np.flatnonzero(np.hypot(fx - ox, fy - oy) > 0.75)
    return float(d[apart[0]]) if len(apart) else np.inf


def _alternative_goals(
    ep: Episode,
    factual: Path,
    s0: float,
    lane: LanePosition,
    ego_xy: np.ndarray,
    k: int,
    sim: SimConfig,
    rng: np.random.Generator,
    horizon_m: float = 20.0,
) -> list[tuple[np.ndarray, Path]]:
    """Up to ``k`` other ego goals (free spots near the ego, the exit) with paths from its pose,
    preferring goals whose paths leave the factual one within ``horizon_m`` (so the ego's future
    differs within the sample's horizon)."""
    lot = ep.lot
    planner = _Planner(lot, sim.geometry)
    found: list[tuple[float, np.ndarray, Path]] = []
    if ep.ego_goal[0] != "exit":
        path = planner.to_exit(lane)
        if path is not None:
            found.append((_divergence(factual, s0, path, horizon_m), lot.exit_point.copy(), path))
    free = np.flatnonzero(ep.free_spots)
    if len(free):
        heading = factual.heading[min(np.searchsorted(factual.s, s0), len(factual.s) - 1)]
        rel = lot.spot_center[free] - ego_xy
        ahead = rel @ heading
        dist = np.hypot(rel[:, 0], rel[:, 1])
        ok = (dist <= sim.cf_radius_m) & (ahead > 2.0)
        # Spots on the ego's aisle a few metres to one horizon ahead first: the ego turns off
        # towards them within the sample's future.
        same = lot.spot_aisle[free] == lane.aisle
        pref = (
            np.where(same & (ahead > 4.0) & (ahead < horizon_m + 6.0), 0.0, 1.0) + rng.random(len(free)) * 0.9
        )
        order = free[ok][np.argsort(pref[ok], kind="stable")][: 4 * k + 4]
        built = 0
        for spot in order:  # infeasible spots fail fast (no route); stop after a few real paths
            path = planner.to_spot(lane, int(spot), rng.random() < sim.reverse_park_share)
            if path is not None:
                found.append(
                    (_divergence(factual, s0, path, horizon_m), lot.spot_center[int(spot)].copy(), path)
                )
                built += 1
                if built >= k + 1:
                    break
    # Goals that diverge within the horizon first (random among them), then the others.
    keys = [(0 if np.isfinite(div) else 1, rng.random()) for div, _, _ in found]
    chosen = [found[i] for i in sorted(range(len(found)), key=lambda i: keys[i])][:k]
    return [(goal, path) for _, goal, path in chosen]


# ----------------------------------------------------------------------------------------------
# A continuous stream (for bags)


def stream(
    seconds: float, seed: int, dlp_map: str | None, rate_hz: float, sim: SimConfig | None = None
) -> tuple[MapPolylines, list[WorldFrame]]:
    """One long episode observed at ``rate_hz``; the ego gets a new goal whenever it arrives."""
    import dataclasses

    # The ego parks, then drives from spot to spot: it never leaves the lot, so it is in every frame.
    sim = dataclasses.replace(sim or SimConfig(), ego_modes=(1.0, 0.0, 0.0))
    ep = None
    for attempt in range(20):
        ep = build_episode(seed, attempt, dlp_map, sim, duration=seconds)
        if ep is not None:
            break
    if ep is None:
        raise RuntimeError(f"seed {seed}: the ego got no feasible plan")
    world = World(ep.specs, 1.0 / rate_hz, sim.kinematics)
    planner = _Planner(ep.lot, sim.geometry)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1_000_003]))
    n = int(round(seconds * rate_hz))
    frames: list[WorldFrame] = []
    parked_since = None
    free = ep.free_spots.copy()
    for k in range(n):
        obs = world.observe()
        rows = np.flatnonzero(obs.present)
        ego_row = int(np.flatnonzero(rows == 0)[0]) if 0 in rows else -1
        if ego_row >= 0:
            frames.append(
                WorldFrame(
                    stamp=k / rate_hz,
                    ids=world.ids[rows].copy(),
                    classes=world.cls[rows].copy(),
                    xy=obs.xy[rows],
                    yaw=obs.yaw[rows],
                    velocity=obs.velocity[rows],
                    sizes=np.stack([world.length[rows], world.width[rows]], 1),
                    ego_row=ego_row,
                )
            )
        # The ego never leaves: when its plan ends it waits, then leaves for another spot.
        if world.state.s[0] >= world.plen[0] - 1e-6:
            now = float(world.state.t[0])
            parked_since = now if parked_since is None else parked_since
            if now - parked_since > 3.0:
                path = _next_ego_plan(ep, world, planner, free, rng)
                if path is not None:
                    world.set_path(0, path, 0.0)
                    world.hold[0] = 0.0
                parked_since = None
        world.step()
    return ep.world_map, frames


def _next_ego_plan(ep: Episode, world: World, planner: _Planner, free: np.ndarray, rng) -> Path | None:
    lot = ep.lot
    obs = world.observe()
    xy, yaw = obs.xy[0], obs.yaw[0]
    d = np.hypot(*(lot.spot_center - xy).T)
    here = int(np.argmin(d))
    pool = np.flatnonzero(free)
    if d[here] > 1.0:
        return None  # not in a spot (cannot happen: every ego plan of a stream ends in one)
    for _ in range(8):
        if len(pool) == 0:
            return None
        target = int(rng.choice(pool))
        path = planner.leave(here, np.array([np.cos(yaw), np.sin(yaw)]), target, rng.random() < 0.3)
        if path is not None:
            free[target] = False
            free[here] = True
            return path
    return None
