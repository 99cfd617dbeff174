"""Figures of samples and what-if predictions (matplotlib, Agg backend; PNG files).

Everything is drawn in the sample's ego-centric frame: ego at the origin facing +x.
Map: ``soft`` pieces thin grey, ``hard`` pieces thick dark. Agents: vehicles as oriented boxes,
pedestrians as discs, coloured by class; past dotted, ground-truth future solid.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pdpp_ros import geometry
from pdpp_ros.schema import AgentClass, Sample

CLASS_COLORS = {
    int(AgentClass.UNKNOWN): "#7f7f7f",
    int(AgentClass.CAR): "#1f77b4",
    int(AgentClass.TRUCK_BUS): "#8c564b",
    int(AgentClass.PEDESTRIAN): "#2ca02c",
    int(AgentClass.CYCLIST): "#9467bd",
}
EGO_COLOR = "#d62728"
CF_COLORS = ("#ff7f0e", "#17becf", "#e377c2", "#bcbd22", "#8c564b", "#7f7f7f")
PEDESTRIAN_DISC_M = 0.5  # CONTRACT.md: pedestrians are 0.5 m discs when their size is unknown


def _save(fig, path: str | Path, tight: bool = True) -> Path:
    """Write ``fig`` to ``path`` (folders made as needed); the caller closes it."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if tight:
        fig.tight_layout()
    fig.savefig(out, bbox_inches="tight")
    return out


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_map(ax, sample: Sample) -> None:
    for pieces, mask, color, width in (
        (sample.map_soft, sample.map_soft_mask, "#b0b0b0", 0.8),
        (sample.map_hard, sample.map_hard_mask, "#303030", 1.8),
    ):
        for piece, m in zip(pieces, mask, strict=False):
            if m.sum() >= 2:
                ax.plot(piece[m, 0], piece[m, 1], color=color, lw=width, zorder=1, solid_capstyle="round")


def _agent_color(sample: Sample, i: int) -> str:
    return EGO_COLOR if i == 0 else CLASS_COLORS.get(int(sample.agent_class[i]), "#7f7f7f")


def _draw_agents(ax, sample: Sample, colors: Sequence[str] | None = None) -> None:
    """Agents at their current pose; ``colors`` (one per agent) replaces the class colours."""
    from matplotlib.patches import Circle, Polygon

    cur = sample.past[:, -1]
    for i in range(sample.num_agents):
        if not sample.past_mask[i, -1]:
            continue
        color = _agent_color(sample, i) if colors is None else colors[i]
        x, y = float(cur[i, 0]), float(cur[i, 1])
        if int(sample.agent_class[i]) == AgentClass.PEDESTRIAN:
            radius = max(float(sample.agent_size[i].max()), PEDESTRIAN_DISC_M) / 2
            ax.add_patch(Circle((x, y), radius, facecolor=color, edgecolor="k", lw=0.5, zorder=4))
        else:
            yaw = float(np.arctan2(cur[i, 3], cur[i, 2]))
            length, width = (float(v) for v in sample.agent_size[i])
            corners = geometry.box_corners(np.array([x, y]), np.array(yaw), length, width)
            ax.add_patch(
                Polygon(corners, closed=True, facecolor=color, edgecolor="k", lw=0.6, alpha=0.85, zorder=4)
            )
            # A nose mark shows the heading.
            nose = np.array([x, y]) + 0.5 * length * np.array([np.cos(yaw), np.sin(yaw)])
            ax.plot([x, nose[0]], [y, nose[1]], color="k", lw=0.6, zorder=5)


def _draw_past(ax, sample: Sample, color: str | None = None, ls: str = ":", label: str | None = None) -> None:
    first = True
    for i in range(sample.num_agents):
        m = sample.past_mask[i]
        if m.sum() >= 2:
            ax.plot(
                sample.past[i, m, 0],
                sample.past[i, m, 1],
                ls=ls,
                lw=1.2,
                color=color or _agent_color(sample, i),
                zorder=3,
                label=label if first else None,
            )
            first = False


def _draw_future(
    ax, sample: Sample, future: np.ndarray, mask: np.ndarray, color=None, ls="-", lw=1.6, label=None
):
    """future (N, T_f, >=2), mask (N, T_f); joined to each agent's current position."""
    first = True
    for i in range(min(sample.num_agents, len(future))):
        m = mask[i]
        if not m.any() or not sample.past_mask[i, -1]:
            continue
        pts = np.concatenate([sample.past[i, -1:, :2], future[i, m, :2]])
        ax.plot(
            pts[:, 0],
            pts[:, 1],
            ls=ls,
            lw=lw,
            color=color or _agent_color(sample, i),
            zorder=3,
            label=label if first else None,
        )
        first = False


def _star(ax, xy, color, size: float, lw: float, zorder: int, label: str | None = None) -> None:
    """A goal or an endpoint: a star with a black rim."""
    named = {} if label is None else {"label": label}
    ax.scatter(
        [xy[0]], [xy[1]], marker="*", s=size, color=color, edgecolor="k", lw=lw, zorder=zorder, **named
    )


def _frame(ax, sample: Sample, extent: float | None) -> None:
    if extent is None:
        pts = [sample.past[sample.past_mask][:, :2]]
        if sample.future_mask.any():
            pts.append(sample.future[sample.future_mask][:, :2])
        allp = np.concatenate(pts)
        extent = float(np.clip(np.abs(allp).max() + 5.0, 12.0, 35.0))
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.set_xlabel("x (m, ego frame)", fontsize=7)
    ax.set_ylabel("y (m)", fontsize=7)


def draw_sample(
    sample: Sample, path: str | Path, extent: float | None = None, title: str | None = None
) -> Path:
    """Draw one sample to a PNG: map pieces (soft thin grey, hard thick dark), agents as boxes and
    discs, past (dotted), ground-truth future (solid) and the futures under each counterfactual
    ego goal (dashed, one colour per goal, goal as a star). Returns the path written."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    try:
        _draw_map(ax, sample)
        _draw_past(ax, sample)
        _draw_future(ax, sample, sample.future, sample.future_mask)
        for k in range(sample.cf_goals.shape[0]):
            color = CF_COLORS[k % len(CF_COLORS)]
            _draw_future(
                ax,
                sample,
                sample.cf_future[k],
                sample.cf_future_mask[k],
                color=color,
                ls="--",
                lw=1.2,
                label=f"future if the ego goes to goal {k + 1}",
            )
            _star(ax, sample.cf_goals[k], color, 160, 0.5, 6)
        end = sample.ego_endpoint
        if np.isfinite(end).all():
            _star(ax, end, EGO_COLOR, 160, 0.5, 6, label="ego's true endpoint")
        _draw_agents(ax, sample)
        _frame(ax, sample, extent)
        counts = np.bincount(sample.agent_class, minlength=len(AgentClass))
        mix = ", ".join(f"{c.name.lower()} {counts[c]}" for c in AgentClass if counts[c])
        ax.set_title(title or f"{sample.scene_id} t={sample.time:.1f}s  ({mix})", fontsize=8)
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(fontsize=7, loc="lower left")
        return _save(fig, path, tight=False)
    finally:
        plt.close(fig)


def draw_whatif(
    sample: Sample,
    whatif_numpy: dict[str, np.ndarray],
    index: int,
    path: str | Path,
    intentions: Sequence[int] = (0, 1, 2, 3),
    extent: float | None = None,
) -> Path:
    """A what-if figure in the style of the paper's Fig. 3: one panel per intention (by default the
    most likely and the next three), each with the map, everyone's past, the ground truth, the
    predicted top scene under that intention (dashed) and the intention endpoint (star).

    ``whatif_numpy`` is ``WhatIf.numpy()`` of a batch; ``index`` picks this sample's row in it.
    """
    plt = _pyplot()
    for key in ("intent_xy", "scenes", "scene_prob"):
        if key not in whatif_numpy:
            raise ValueError(f"draw_whatif: whatif_numpy lacks {key!r} (pass WhatIf.numpy())")
    intent_xy = np.asarray(whatif_numpy["intent_xy"])[index]  # (I, 2)
    intent_prob = np.asarray(whatif_numpy.get("intent_prob", np.full(intent_xy.shape[:1], np.nan)))
    if intent_prob.ndim == 2:
        intent_prob = intent_prob[index]
    scenes = np.asarray(whatif_numpy["scenes"])[index]  # (I, S, N, T_f, 2)
    scene_prob = np.asarray(whatif_numpy["scene_prob"])[index]  # (I, S)
    agent_mask = whatif_numpy.get("agent_mask")
    agent_mask = None if agent_mask is None else np.asarray(agent_mask)[index].astype(bool)
    n_int = intent_xy.shape[0]
    chosen = [k for k in intentions if 0 <= k < n_int]
    if not chosen:
        raise ValueError(f"draw_whatif: none of the intentions {tuple(intentions)} exists (I = {n_int})")
    n = sample.num_agents
    fig, axes = plt.subplots(1, len(chosen), figsize=(4.2 * len(chosen), 4.4), dpi=110, squeeze=False)
    try:
        for ax, k in zip(axes[0], chosen, strict=False):
            top = int(np.argmax(scene_prob[k]))
            pred = scenes[k, top, :n]  # (N, T_f, 2)
            _draw_map(ax, sample)
            _draw_past(ax, sample)
            _draw_future(
                ax, sample, sample.future, sample.future_mask, color="#404040", lw=1.0, label="ground truth"
            )
            pmask = np.ones(pred.shape[:2], bool) & sample.past_mask[: len(pred), -1:]
            if agent_mask is not None:
                pmask &= agent_mask[: len(pred), None]
            _draw_future(ax, sample, pred, pmask, ls="--", lw=1.5, label="predicted top scene")
            _star(ax, intent_xy[k], "gold", 220, 0.6, 7, label="intention")
            _draw_agents(ax, sample)
            _frame(ax, sample, extent)
            prob = intent_prob[k] if k < len(intent_prob) else np.nan
            name = "most likely intention" if k == 0 else f"intention {k}"
            ptxt = f"p={prob:.2f}, " if np.isfinite(prob) else ""
            ax.set_title(f"{name} ({ptxt}scene p={scene_prob[k, top]:.2f})", fontsize=8)
        axes[0][0].legend(fontsize=6, loc="lower left")
        return _save(fig, path)
    finally:
        plt.close(fig)


# The paper's Fig. 3 colours: past blue, ground truth red, predictions green, the ego black, the
# others grey; the most likely intention a red star, the others green stars. The agent that
# reacts most is orange.
PAPER_PAST, PAPER_TRUTH, PAPER_PRED = "#1f4fd8", "#d62728", "#1a9641"
PAPER_EGO, PAPER_OTHER, REACT_COLOR = "#111111", "#9a9a9a", "#ff7f0e"
LABEL_BOX = {"boxstyle": "round,pad=0.15", "facecolor": "white", "edgecolor": "none", "alpha": 0.8}


def _zoom(ax, points: np.ndarray, margin: float = 5.0, least: float = 10.0) -> None:
    """A square window around ``points (P, 2)`` (finite ones), ``margin`` metres beyond them."""
    pts = points[np.isfinite(points).all(-1)]
    if len(pts) == 0:
        return
    lo, hi = pts.min(0), pts.max(0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2 + margin, least)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)


def reaction_panels(
    scenes: np.ndarray, scene_prob: np.ndarray, base: int, intention: int, agent: int, panels: int = 4
) -> tuple[list[int], np.ndarray]:
    """The intentions a reaction figure shows: ``base`` (the most likely), ``intention`` (the one
    ``agent`` reacts to most) and those of the next largest moves of ``agent``, up to ``panels``;
    and ``agent``'s largest move under every intention (I,), metres from its ``base`` future."""
    from pdpp_ros.evaluate.reaction import top_scenes

    top = top_scenes(scenes, scene_prob)[:, agent]  # (I, T, 2)
    moves = np.linalg.norm(top - top[base][None], axis=-1).max(-1)
    rest = [int(k) for k in np.argsort(-moves, kind="stable") if k not in (base, intention)]
    return [base, intention, *rest][: max(2, panels)], moves


def draw_reaction(
    sample: Sample,
    whatif_numpy: dict[str, np.ndarray],
    index: int,
    reaction,
    path: str | Path,
    panels: int = 4,
    extent: float | None = None,
) -> Path:
    """A what-if figure of one predicted reaction (:class:`pdpp_ros.evaluate.reaction.Reaction`),
    in the style of the paper's Fig. 3: the most likely intention (red star) first, then the
    intention the agent reacts to most and the next ones (green stars); past blue, ground truth
    red, the predicted top scene green, the ego black, the others grey. The reacting agent is
    orange: its predicted future (thick) in every panel, its future under the most likely
    intention (thin, dotted) beside it in the others, and a line between the two at the step
    where they are furthest apart, labelled with that distance. The titles name the agent (track
    id) and its move in metres.

    ``whatif_numpy`` as for :func:`draw_whatif` (ego frame; ``index`` picks the row).
    """
    from matplotlib.lines import Line2D

    from pdpp_ros.evaluate.reaction import top_scenes

    plt = _pyplot()
    intent_xy = np.asarray(whatif_numpy["intent_xy"])[index]
    intent_prob = np.asarray(whatif_numpy["intent_prob"])[index]
    scenes = np.asarray(whatif_numpy["scenes"])[index]  # (I, S, N, T, 2)
    scene_prob = np.asarray(whatif_numpy["scene_prob"])[index]
    a, base = reaction.agent, reaction.base
    if not 0 < a < min(sample.num_agents, scenes.shape[2]):
        raise ValueError(f"draw_reaction: agent row {a} is not a non-ego agent of the sample")
    chosen, moves = reaction_panels(scenes, scene_prob, base, reaction.intention, a, panels)
    top = top_scenes(scenes, scene_prob)  # (I, N, T, 2)
    n = min(sample.num_agents, top.shape[1])
    kind = AgentClass(int(sample.agent_class[a])).name.lower()
    colors = [PAPER_EGO] + [PAPER_OTHER] * (sample.num_agents - 1)
    colors[a] = REACT_COLOR
    others = np.ones((n, top.shape[2]), bool) & sample.past_mask[:n, -1:]
    others[a] = False
    here = sample.past[a, -1, :2]
    # The window: the ego, the reacting agent and its futures, and the intentions shown.
    window = np.concatenate([np.zeros((1, 2)), here[None], top[chosen, a].reshape(-1, 2), intent_xy[chosen]])
    fig, axes = plt.subplots(1, len(chosen), figsize=(4.2 * len(chosen), 4.7), dpi=110, squeeze=False)
    try:
        for ax, k in zip(axes[0], chosen, strict=False):
            _draw_map(ax, sample)
            _draw_past(ax, sample, color=PAPER_PAST, ls="-")
            _draw_future(ax, sample, sample.future, sample.future_mask, color=PAPER_TRUTH, lw=1.0)
            _draw_future(ax, sample, top[k, :n], others, color=PAPER_PRED, ls="--", lw=1.4)
            mine = np.concatenate([here[None], top[k, a]])
            ax.plot(mine[:, 0], mine[:, 1], color=REACT_COLOR, lw=2.6, ls="-", zorder=6)
            if k != base:
                ref = np.concatenate([here[None], top[base, a]])
                ax.plot(ref[:, 0], ref[:, 1], color=REACT_COLOR, lw=1.2, ls=":", zorder=6)
                t = int(np.argmax(np.linalg.norm(top[k, a] - top[base, a], axis=-1)))
                ax.annotate(  # from where it would be to where it goes instead
                    "",
                    top[k, a, t],
                    xytext=top[base, a, t],
                    arrowprops={"arrowstyle": "->", "color": "k", "lw": 1.0},
                    zorder=7,
                )
                ax.annotate(
                    f"{moves[k]:.2f} m",
                    (top[base, a, t] + top[k, a, t]) / 2,
                    xytext=(6, 6),
                    textcoords="offset points",
                    fontsize=8,
                    fontweight="bold",
                    color=REACT_COLOR,
                    bbox=LABEL_BOX,
                    zorder=8,
                )
            _star(ax, intent_xy[k], PAPER_TRUTH if k == base else PAPER_PRED, 240, 0.6, 7)
            _draw_agents(ax, sample, colors)
            ax.annotate(
                f"id {reaction.agent_id}",
                here,
                xytext=(8, -12),
                textcoords="offset points",
                fontsize=7,
                bbox=LABEL_BOX,
                zorder=8,
            )
            _frame(ax, sample, extent)
            if extent is None:
                _zoom(ax, window)
            p = intent_prob[k] if k < len(intent_prob) else np.nan
            ptxt = f" (p={p:.2f})" if np.isfinite(p) else ""
            if k == base:
                title = f"most likely intention{ptxt}"
            else:
                title = f"intention {k}{ptxt}: agent {reaction.agent_id} moves {moves[k]:.2f} m"
            ax.set_title(title, fontsize=8, fontweight="bold" if k == reaction.intention else None)
        legend = [
            Line2D([], [], color=PAPER_PAST, lw=1.2, label="past"),
            Line2D([], [], color=PAPER_TRUTH, lw=1.0, label="ground truth"),
            Line2D([], [], color=PAPER_PRED, lw=1.4, ls="--", label="predicted top scene"),
            Line2D([], [], color=REACT_COLOR, lw=2.6, label=f"agent {reaction.agent_id} ({kind}), predicted"),
            Line2D([], [], color=REACT_COLOR, lw=1.2, ls=":", label="... under the most likely intention"),
        ]
        axes[0][0].legend(handles=legend, fontsize=6, loc="lower left")
        fig.suptitle(
            f"t = {reaction.stamp:.1f} s: agent {reaction.agent_id} ({kind}) reacts most, "
            f"{reaction.metres:.2f} m (largest distance over the {top.shape[2]} steps between its "
            f"predicted futures under the most likely intention and intention {reaction.intention})",
            fontsize=9,
        )
        return _save(fig, path)
    finally:
        plt.close(fig)
