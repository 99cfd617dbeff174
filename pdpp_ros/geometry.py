"""Plane geometry shared by the simulator, the data readers, the model's potentials and the metrics.

Conventions: poses are ``(x, y, yaw)`` in metres and radians; arrays put coordinates last.
Nothing here imports torch or ROS; functions are vectorised over leading dimensions.
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray


def wrap_angle(angle: Array | float) -> Array:
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(yaw: float) -> Array:
    """2x2 rotation matrix by ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def to_local(points: Array, origin: Array) -> Array:
    """World points ``(..., 2)`` into the frame at ``origin = (x, y, yaw)``."""
    origin = np.asarray(origin, dtype=np.float64)
    rel = np.asarray(points, dtype=np.float64) - origin[:2]
    c, s = np.cos(origin[2]), np.sin(origin[2])
    return np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], axis=-1)


def to_world(points: Array, origin: Array) -> Array:
    """Inverse of :func:`to_local`: local points ``(..., 2)`` back into the world frame."""
    origin = np.asarray(origin, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    x = c * pts[..., 0] - s * pts[..., 1] + origin[0]
    y = s * pts[..., 0] + c * pts[..., 1] + origin[1]
    return np.stack([x, y], axis=-1)


def vectors_to_local(vectors: Array, yaw: float) -> Array:
    """Free vectors ``(..., 2)`` (velocities, accelerations) rotated by ``-yaw``."""
    v = np.asarray(vectors, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)


def vectors_to_world(vectors: Array, yaw: float) -> Array:
    """Inverse of :func:`vectors_to_local`."""
    return vectors_to_local(vectors, -yaw)


def heading_from_motion(xy: Array, initial_yaw: Array | float, min_step: float = 0.05) -> Array:
    """Headings along trajectories ``(..., T, 2)`` from the direction of motion.

    Where the displacement of a step is under ``min_step`` metres the last known heading is
    kept (``initial_yaw`` before the first step), as CONTRACT.md's overlap metric asks.
    Returns ``(..., T)``.
    """
    xy = np.asarray(xy, dtype=np.float64)
    prev = np.concatenate([xy[..., :1, :] * np.nan, xy[..., :-1, :]], axis=-2)
    step = xy - prev
    yaw = np.empty(xy.shape[:-1])
    last = np.broadcast_to(np.asarray(initial_yaw, dtype=np.float64), xy.shape[:-2]).copy()
    for t in range(xy.shape[-2]):
        if t == 0:
            yaw[..., 0] = last
            continue
        d = step[..., t, :]
        moving = np.hypot(d[..., 0], d[..., 1]) >= min_step
        last = np.where(moving, np.arctan2(d[..., 1], d[..., 0]), last)
        yaw[..., t] = last
    return yaw


def box_corners(center: Array, yaw: Array, length: Array, width: Array) -> Array:
    """Corners ``(..., 4, 2)`` of oriented boxes, counter-clockwise from front-left."""
    center = np.asarray(center, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    hl = np.asarray(length, dtype=np.float64) / 2.0
    hw = np.asarray(width, dtype=np.float64) / 2.0
    c, s = np.cos(yaw), np.sin(yaw)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    lx = signs[:, 0] * hl[..., None]
    ly = signs[:, 1] * hw[..., None]
    x = center[..., 0, None] + c[..., None] * lx - s[..., None] * ly
    y = center[..., 1, None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([x, y], axis=-1)


def polygons_intersect(a: Array, b: Array) -> Array:
    """Whether convex polygons ``a (..., Na, 2)`` and ``b (..., Nb, 2)`` intersect (SAT).

    Touching counts as intersecting. Returns a bool array of the broadcast leading shape.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    separated = np.zeros(np.broadcast_shapes(a.shape[:-2], b.shape[:-2]), dtype=bool)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=-2) - poly
        normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # (..., E, 2)
        pa = np.einsum("...ed,...vd->...ev", normals, a)
        pb = np.einsum("...ed,...vd->...ev", normals, b)
        gap = (pa.min(-1) > pb.max(-1) + 1e-12) | (pb.min(-1) > pa.max(-1) + 1e-12)
        separated |= gap.any(-1)
    return ~separated


def point_segment_distance(points: Array, seg_a: Array, seg_b: Array) -> Array:
    """Distance from points ``(..., 2)`` to segments ``a -> b`` (broadcast)."""
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(seg_a, dtype=np.float64)
    ab = np.asarray(seg_b, dtype=np.float64) - a
    denom = np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip(((p - a) * ab).sum(-1) / denom, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1)


def segments_intersect(p1: Array, p2: Array, q1: Array, q2: Array) -> Array:
    """Whether segments ``p1-p2`` and ``q1-q2`` intersect (collinear touching included)."""

    def cross(o: Array, a: Array, b: Array) -> Array:
        return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (
            b[..., 0] - o[..., 0]
        )

    p1, p2, q1, q2 = (np.asarray(v, dtype=np.float64) for v in (p1, p2, q1, q2))
    d1, d2 = cross(q1, q2, p1), cross(q1, q2, p2)
    d3, d4 = cross(p1, p2, q1), cross(p1, p2, q2)
    proper = ((d1 > 0) != (d2 > 0)) & ((d3 > 0) != (d4 > 0)) & (d1 != 0) & (d2 != 0)

    def on_segment(a: Array, b: Array, c: Array, d: Array) -> Array:
        return (
            (np.abs(d) < 1e-12)
            & (np.minimum(a[..., 0], b[..., 0]) - 1e-12 <= c[..., 0])
            & (c[..., 0] <= np.maximum(a[..., 0], b[..., 0]) + 1e-12)
            & (np.minimum(a[..., 1], b[..., 1]) - 1e-12 <= c[..., 1])
            & (c[..., 1] <= np.maximum(a[..., 1], b[..., 1]) + 1e-12)
        )

    touch = on_segment(q1, q2, p1, d1) | on_segment(q1, q2, p2, d2)
    touch |= on_segment(p1, p2, q1, d3) | on_segment(p1, p2, q2, d4)
    return proper | touch


def polygon_hits_polyline(polygon: Array, polyline: Array, mask: Array | None = None) -> bool:
    """Whether a convex polygon ``(V, 2)`` touches a polyline ``(L, 2)`` (masked points dropped).

    True when an edge crosses a polyline segment or a polyline point lies inside the polygon.
    """
    line = np.asarray(polyline, dtype=np.float64)
    if mask is not None:
        line = line[np.asarray(mask, dtype=bool)]
    if len(line) == 0:
        return False
    poly = np.asarray(polygon, dtype=np.float64)
    edges_a, edges_b = poly, np.roll(poly, -1, axis=0)
    if len(line) >= 2:
        hit = segments_intersect(edges_a[:, None], edges_b[:, None], line[None, :-1], line[None, 1:])
        if hit.any():
            return True
    # A polyline wholly inside the polygon: test its first point.
    e = edges_b - edges_a
    rel = line[0] - edges_a
    side = e[:, 0] * rel[:, 1] - e[:, 1] * rel[:, 0]
    return bool((side >= 0).all() or (side <= 0).all())


def resample_polyline(points: Array, spacing: float) -> Array:
    """A polyline ``(L, 2)`` resampled at (about) even arc-length ``spacing``; ends kept."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return pts.copy()
    seg = np.hypot(*np.diff(pts, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 0:
        return pts[:1].copy()
    n = max(int(np.ceil(arc[-1] / spacing)), 1) + 1
    s = np.linspace(0.0, arc[-1], n)
    return np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], axis=-1)


def tile_polylines(
    polylines: list[Array],
    origin: Array,
    radius: float,
    max_pieces: int,
    points_per_piece: int,
    spacing: float,
) -> tuple[Array, Array]:
    """World polylines into fixed-size local pieces near ``origin``.

    Each polyline is resampled at ``spacing``, moved into the frame at ``origin``, cut into
    pieces of ``points_per_piece`` points (consecutive pieces share an end point), and pieces
    with no point within ``radius`` are dropped; the ``max_pieces`` nearest are kept.
    Returns ``pieces (max_pieces, points_per_piece, 2)`` float32 and ``mask`` of the same
    leading shape (bool).
    """
    pieces: list[Array] = []
    dists: list[float] = []
    step = points_per_piece - 1
    center = np.asarray(origin, dtype=np.float64)[:2]
    for line in polylines:
        line = np.asarray(line, dtype=np.float64)
        if line.ndim != 2 or line.shape[-1] != 2 or len(line) == 0 or not np.isfinite(line).all():
            continue
        # Quick reject (same result, far cheaper on large maps): resampled points lie on the
        # segments, inside the bounding box, so a box farther than ``radius`` yields no piece.
        gap = np.maximum(np.maximum(line.min(0) - center, center - line.max(0)), 0.0)
        if gap[0] * gap[0] + gap[1] * gap[1] > (radius + 1e-6) ** 2:
            continue
        local = to_local(resample_polyline(line, spacing), origin)
        for start in range(0, max(len(local) - 1, 1), step):
            piece = local[start : start + points_per_piece]
            d = float(np.hypot(piece[:, 0], piece[:, 1]).min())
            if d <= radius:
                pieces.append(piece)
                dists.append(d)
    out = np.zeros((max_pieces, points_per_piece, 2), dtype=np.float32)
    mask = np.zeros((max_pieces, points_per_piece), dtype=bool)
    for slot, idx in enumerate(np.argsort(dists, kind="stable")[:max_pieces]):
        piece = pieces[idx]
        out[slot, : len(piece)] = piece
        mask[slot, : len(piece)] = True
    return out, mask
