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


def _draw_agents(ax, sample: Sample) -> None:
    from matplotlib.patches import Circle, Polygon

    cur = sample.past[:, -1]
    for i in range(sample.num_agents):
        if not sample.past_mask[i, -1]:
            continue
        color = _agent_color(sample, i)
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


def _draw_past(ax, sample: Sample) -> None:
    for i in range(sample.num_agents):
        m = sample.past_mask[i]
        if m.sum() >= 2:
            ax.plot(
                sample.past[i, m, 0],
                sample.past[i, m, 1],
                ls=":",
                lw=1.2,
                color=_agent_color(sample, i),
                zorder=3,
            )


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
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, bbox_inches="tight")
    finally:
        plt.close(fig)
    return out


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
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(out, bbox_inches="tight")
    finally:
        plt.close(fig)
    return out
