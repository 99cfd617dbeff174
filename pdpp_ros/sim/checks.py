"""Physical-plausibility checks of trajectories (world frame), used by the tests and the benchmark."""

from __future__ import annotations

import numpy as np

from pdpp_ros import geometry
from pdpp_ros.schema import AgentClass

VEHICLE_CLASSES = (AgentClass.CAR, AgentClass.TRUCK_BUS, AgentClass.CYCLIST)
MAX_SPEED = {
    AgentClass.CAR: 4.05,
    AgentClass.TRUCK_BUS: 3.05,
    AgentClass.CYCLIST: 4.55,
    AgentClass.PEDESTRIAN: 1.72,
}
MAX_ACCEL = 4.6  # m/s^2 over one 0.4 s step (emergency braking is 4.0)
MAX_CURVATURE = 0.36  # 1/m: the tightest arcs of the paths (radius about 3 m)


def trajectory_violations(xy, yaw, velocity, mask, classes, dt, accel: float = MAX_ACCEL) -> list[str]:
    """Messages for every agent whose track breaks speed, acceleration (``accel`` m/s^2),
    continuity or curvature.

    xy (A, T, 2), yaw (A, T), velocity (A, T, 2), mask (A, T), classes (A,)."""
    problems = []
    for i in range(len(xy)):
        cls = AgentClass(int(classes[i]))
        rows = np.flatnonzero(mask[i])
        if len(rows) < 2:
            continue
        if not (np.diff(rows) == 1).all():
            problems.append(f"agent {i}: reappears after vanishing")
        speed = np.hypot(*velocity[i, rows].T)
        if speed.max() > MAX_SPEED[cls]:
            problems.append(f"agent {i} ({cls.name}): speed {speed.max():.2f} m/s")
        both = rows[1:][np.diff(rows) == 1]
        step = xy[i, both] - xy[i, both - 1]
        dist = np.hypot(*step.T)
        # No jumps: the displacement matches the mean speed over the step.
        mean_speed = 0.5 * (np.hypot(*velocity[i, both].T) + np.hypot(*velocity[i, both - 1].T))
        if (dist > mean_speed * dt + 0.35).any():
            k = int(np.argmax(dist - mean_speed * dt))
            problems.append(f"agent {i}: jump of {dist[k]:.2f} m at speed {mean_speed[k]:.2f} m/s")
        # Velocity vectors turn on curves; the change of speed is what the limits bound.
        dspeed = np.abs(np.hypot(*velocity[i, both].T) - np.hypot(*velocity[i, both - 1].T)) / dt
        if dspeed.max() > accel:
            problems.append(f"agent {i} ({cls.name}): acceleration {dspeed.max():.2f} m/s^2")
        if cls in VEHICLE_CLASSES:
            dyaw = np.abs(geometry.wrap_angle(yaw[i, both] - yaw[i, both - 1]))
            moved = dist > 0.2
            if moved.any() and (dyaw[moved] > MAX_CURVATURE * dist[moved] + 0.05).any():
                k = np.flatnonzero(moved)[np.argmax((dyaw - MAX_CURVATURE * dist)[moved])]
                problems.append(f"agent {i}: turns {dyaw[k]:.2f} rad over {dist[k]:.2f} m")
    return problems


def parked_car_hits(xy, yaw, sizes, mask, classes, parked: np.ndarray, shrink: float = 0.1) -> list[str]:
    """Moving vehicles whose box (shrunk by ``shrink`` m a side) overlaps a parked car's box.

    parked (P, 5): x, y, yaw, length, width."""
    if len(parked) == 0:
        return []
    pbox = geometry.box_corners(parked[:, :2], parked[:, 2], parked[:, 3], parked[:, 4])
    hits = []
    for i in range(len(xy)):
        if AgentClass(int(classes[i])) not in VEHICLE_CLASSES:
            continue
        rows = np.flatnonzero(mask[i])
        if len(rows) == 0:
            continue
        boxes = geometry.box_corners(
            xy[i, rows],
            yaw[i, rows],
            np.full(len(rows), sizes[i, 0] - 2 * shrink),
            np.full(len(rows), sizes[i, 1] - 2 * shrink),
        )
        near = np.hypot(*(xy[i, rows][:, None] - parked[None, :, :2]).transpose(2, 0, 1)) < 7.0
        for t, p in zip(*np.nonzero(near), strict=False):
            if geometry.polygons_intersect(boxes[t], pbox[p]):
                hits.append(f"agent {i} at step {rows[t]} overlaps parked car {p}")
                break
    return hits


def vehicle_overlaps(xy, yaw, sizes, mask, classes, shrink: float = 0.1) -> int:
    """Number of (step, pair) overlaps between moving vehicles' boxes."""
    veh = np.array([AgentClass(int(c)) in VEHICLE_CLASSES for c in classes])
    count = 0
    rows = np.flatnonzero(veh)
    for t in range(xy.shape[1]):
        here = rows[mask[rows, t]]
        if len(here) < 2:
            continue
        boxes = geometry.box_corners(
            xy[here, t], yaw[here, t], sizes[here, 0] - 2 * shrink, sizes[here, 1] - 2 * shrink
        )
        for a in range(len(here)):
            for b in range(a + 1, len(here)):
                if np.hypot(*(xy[here[a], t] - xy[here[b], t])) < 9 and geometry.polygons_intersect(
                    boxes[a], boxes[b]
                ):
                    count += 1
    return count
