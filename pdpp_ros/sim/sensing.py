"""What each agent of the :class:`~pdpp_ros.sim.world.World` sees ahead, and the speed it aims for.

Other agents are seen as discs (three along a vehicle, one for a pedestrian) now and where
they will be after ``Kinematics.lookahead_s`` on their own paths. Probes along each active
agent's path ahead find the free distance to a body now and to a predicted one; a body part
about to touch another stops the agent as if it were in the path. Conflicts: an agent in the
path now is always respected; one predicted to cross it is yielded to unless both paths
conflict and this agent is the nearer one to the conflict (ties: the lower id goes first).
Pedestrians also step aside for approaching vehicles.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from pdpp_ros.sim.world import World


def speed_targets(world: World, act: np.ndarray, obs: np.ndarray):
    """Speed targets (len(act),), the free distance to bodies in the path now, and the
    pedestrians' sideways targets."""
    st, kin = world.state, world.kin
    n_obs = len(obs)
    # Bodies of every present agent as discs: 3 now (+ 2 predicted centres for movers).
    ox, oy, ohx, ohy, og = world.path_pose(obs, st.s[obs])
    ogear = np.where(np.interp(og, world.G, world.GEAR) >= 0, 1.0, -1.0)
    olat = st.lat[obs]
    ox, oy = ox - ohy * olat, oy + ohx * olat
    o_ped = world.is_ped[obs]
    half = np.maximum(world.length[obs] - world.width[obs], 0.0) / 2
    offs = np.stack([-half, np.zeros_like(half), half], 1)  # (O, 3)
    rad = np.where(o_ped, kin.ped_radius, world.width[obs] / 2)
    o_next = world.next_stop(obs, st.s[obs])
    moving = (st.v[obs] > 0.3) & (st.s[obs] < world.plen[obs]) & (st.t[obs] >= world.hold[obs])
    taus = np.asarray(kin.lookahead_s, float)
    ps = np.minimum(st.s[obs][:, None] + st.v[obs][:, None] * taus[None], o_next[:, None])  # (O, 2)
    prx, pry, phx, phy, _ = world.path_pose(np.repeat(obs, len(taus)), ps.ravel())
    nan = np.where(moving, 0.0, np.nan)[:, None, None]
    # Predicted bodies: three discs along the predicted heading, like the current ones.
    pred_x = (prx.reshape(ps.shape)[:, :, None] + phx.reshape(ps.shape)[:, :, None] * offs[:, None]) + nan
    pred_y = (pry.reshape(ps.shape)[:, :, None] + phy.reshape(ps.shape)[:, :, None] * offs[:, None]) + nan
    n_pred = pred_x.shape[1] * 3
    disc_x = np.concatenate(
        [ox[:, None] + ohx[:, None] * offs, pred_x.reshape(n_obs, n_pred)], 1
    )  # (O, 3 + 6)
    disc_y = np.concatenate([oy[:, None] + ohy[:, None] * offs, pred_y.reshape(n_obs, n_pred)], 1)
    # The active agents are a subset of the present ones.
    ai = np.searchsorted(obs, act)
    n_act = len(act)
    ped = o_ped[ai]
    s_act = st.s[act]
    a_x, a_y, a_hx, a_hy, a_gear = (
        ox[ai] + ohy[ai] * olat[ai],
        oy[ai] - ohx[ai] * olat[ai],
        ohx[ai],
        ohy[ai],
        ogear[ai],
    )
    spacing = np.where(ped, kin.ped_probe_spacing, kin.vehicle_probe_spacing)
    dk = spacing[:, None] * np.arange(kin.probe_count)[None]  # (I, K)
    front = np.where(ped, 0.0, world.length[act] / 2)
    nxt = o_next[ai]
    reach = front + dk[:, -1]
    probe_s = s_act[:, None] + front[:, None] + dk
    valid = probe_s <= nxt[:, None] + front[:, None] + 1e-6
    # Candidate pairs (active i, present j), only within the same copy of the scene (rows of
    # a copy are contiguous), not oneself, not pedestrian-pedestrian, and within reach.
    b_obs, b_act = world.branch[obs], world.branch[act]
    lo = np.searchsorted(b_obs, b_act, "left")
    count = np.searchsorted(b_obs, b_act, "right") - lo
    pi = np.repeat(np.arange(n_act), count)
    pj = lo[pi] + np.arange(len(pi)) - np.repeat(np.cumsum(count) - count, count)
    keep = (ai[pi] != pj) & ~(ped[pi] & o_ped[pj])
    sep = np.hypot(a_x[pi] - ox[pj], a_y[pi] - oy[pj])
    keep &= sep < reach[pi] + world.length[obs][pj] / 2 + st.v[obs][pj] * taus[-1] + 1.0
    pi, pj = pi[keep], pj[keep]
    n_pairs = len(pi)
    cur_p = np.full(n_pairs, np.inf)  # free distance along i's path to j's body now
    pred_p = np.full(n_pairs, np.inf)  # ... to where j will be
    if n_pairs:
        rows_i = np.unique(pi)
        sel = np.zeros(n_act, np.int64)
        sel[rows_i] = np.arange(len(rows_i))
        px, py, *_ = world.path_pose(np.repeat(act[rows_i], kin.probe_count), probe_s[rows_i].ravel())
        px = px.reshape(len(rows_i), -1)[sel[pi]]  # (P, K)
        py = py.reshape(len(rows_i), -1)[sel[pi]]
        margin = np.where(ped, kin.ped_margin, kin.vehicle_margin)
        body = np.where(ped, kin.ped_radius, world.width[act] / 2) + margin
        caution = np.where(ped[pi] & ~o_ped[pj], kin.ped_caution, 0.0)
        thr2 = ((body[pi] + rad[pj] + caution) ** 2)[:, None, None]
        dk_p, valid_p = dk[pi], valid[pi]

        def first_hit(sel_pairs: np.ndarray, discs: slice) -> np.ndarray:
            """Distance along the path to the first probe touching any of the discs (P',)."""
            dx = px[sel_pairs][:, :, None] - disc_x[pj[sel_pairs], discs][:, None]
            dy = py[sel_pairs][:, :, None] - disc_y[pj[sel_pairs], discs][:, None]
            hit = ((dx * dx + dy * dy) < thr2[sel_pairs]).any(2) & valid_p[sel_pairs]  # (P', K)
            return np.where(hit.any(1), dk_p[sel_pairs][np.arange(len(hit)), hit.argmax(1)], np.inf)

        cur_p = first_hit(np.arange(n_pairs), slice(0, 3))
        movers = np.flatnonzero(moving[pj])  # only moving agents have predicted bodies
        pred_p[movers] = first_hit(movers, slice(3, None))
    # Body contact: a body part of ours (a turning car's swinging end) about to touch another
    # body, with our motion closing the gap, stops us as if it were in the path.
    if n_pairs:
        own_x = (a_x[:, None] + a_hx[:, None] * offs[ai])[pi]  # (P, 3)
        own_y = (a_y[:, None] + a_hy[:, None] * offs[ai])[pi]
        gx = disc_x[pj, None, :3] - own_x[:, :, None]  # (P, 3 own, 3 other)
        gy = disc_y[pj, None, :3] - own_y[:, :, None]
        reach2 = (rad[ai][pi] + rad[pj] + kin.contact_margin)[:, None, None] ** 2
        closing = gx * (a_hx * a_gear)[pi, None, None] + gy * (a_hy * a_gear)[pi, None, None] > 0
        touching = ((gx * gx + gy * gy < reach2) & closing).any((1, 2)) & ~(ped[pi] | o_ped[pj])
        cur_p = np.where(touching, 0.0, cur_p)
    # Conflict resolution on pairs: find each pair's reverse (j's view of i), if j is active.
    d_any = np.minimum(cur_p, pred_p)
    n_all = world.num_agents
    keys = act[pi] * n_all + obs[pj]  # sorted: pairs come ordered by (i, j)
    rev = obs[pj] * n_all + act[pi]
    at = np.minimum(np.searchsorted(keys, rev), max(n_pairs - 1, 0))
    found = (keys[at] == rev) if n_pairs else np.zeros(0, bool)
    other_d = np.where(found, d_any[at] if n_pairs else d_any, np.inf)
    mutual = np.isfinite(other_d) & np.isfinite(d_any)
    # Who can still stop before the conflict comfortably? One who cannot goes first.
    v_act, v_obs = st.v[act], st.v[obs]
    self_stops = d_any >= v_act[pi] ** 2 / (2 * kin.brake_comfort) + kin.min_gap
    other_stops = other_d >= v_obs[pj] ** 2 / (2 * kin.brake_comfort) + kin.min_gap
    nearer = (d_any < other_d) | ((d_any == other_d) & (act[pi] < obs[pj]))
    goes_first = ~self_stops | (other_stops & nearer)
    pred_p = np.where(mutual & goes_first, np.inf, pred_p)
    # Speed of what is ahead along our motion (for following a moving agent).
    vel_o = v_obs * moving
    v_along = np.maximum(
        a_hx[pi] * a_gear[pi] * (ohx * ogear * vel_o)[pj] + a_hy[pi] * a_gear[pi] * (ohy * ogear * vel_o)[pj],
        0.0,
    )
    gap = kin.min_gap * np.where(ped, 0.5, 1.0) + kin.time_gap * v_act * ~ped
    brake = kin.brake_comfort
    room_cur = cur_p - gap[pi]
    v_cur = np.where(room_cur <= 0, 0.0, v_along + world.stop_speed(room_cur, v_act[pi]))
    v_pred = world.stop_speed(pred_p - gap[pi], v_act[pi])
    v_obst = _group_min(np.minimum(v_cur, v_pred), pi, n_act)
    # Path limits: speed, reversing, curvature ahead, the next stop.
    v_lim = np.where(a_gear < 0, np.minimum(world.vmax[act], kin.reverse_speed), world.vmax[act])
    g_probe = world.base[act][:, None] + np.minimum(probe_s, world.plen[act][:, None])
    kappa = np.interp(g_probe, world.G, world.K)
    v_curve = np.sqrt(kin.lat_accel_max / np.maximum(kappa, 1e-3) + 2 * brake * dk)
    v_curve = np.where(valid & ~ped[:, None], v_curve, np.inf).min(1)
    v_stop = world.stop_speed(nxt - s_act, v_act)
    v_target = np.minimum(np.minimum(v_lim, v_curve), np.minimum(v_stop, v_obst))
    hard_room = _group_min(cur_p - 0.3, pi, n_act)
    # Pedestrians step aside (to their right) for vehicles near them now or soon.
    aside = np.zeros(n_act)
    veh_pairs = ped[pi] & ~o_ped[pj] & moving[pj]
    if veh_pairs.any():
        qi, qj = pi[veh_pairs], pj[veh_pairs]
        d = np.hypot(a_x[qi, None] - disc_x[qj], a_y[qi, None] - disc_y[qj])
        close = _group_min(np.nan_to_num(d, nan=np.inf).min(1), qi, n_act) < kin.step_aside_range_m
        pk = np.flatnonzero(close)
        # Only on straight walks: round a corner back on the path.
        turning = (np.abs(np.interp(g_probe[pk], world.G, world.TURN)) > 0.05).any(1)
        aside[pk] = np.where(turning, 0.0, -kin.step_aside_m)
    return v_target, hard_room, aside


def _group_min(values: np.ndarray, groups: np.ndarray, n: int) -> np.ndarray:
    """Minimum of ``values`` per group (``groups`` sorted ascending, ids in 0..n-1); inf if empty."""
    out = np.full(n, np.inf)
    if len(values):
        starts = np.flatnonzero(np.concatenate([[True], groups[1:] != groups[:-1]]))
        out[groups[starts]] = np.minimum.reduceat(values, starts)
    return out
