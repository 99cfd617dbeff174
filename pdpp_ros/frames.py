"""What is observed at one instant, world frame: one set of columns for every agent row.

:class:`TrackRows` are the columns (id, class, position, heading, velocity, size) of ``N``
agents; a tracks message carries exactly these. :class:`WorldFrame` is the same rows with a
stamp and the ego's row marked (simulator, DLP and inD readers, bags); its :meth:`~WorldFrame.
ego_state` and :meth:`~WorldFrame.others` are what the contract's two input topics carry, and
:meth:`WorldFrame.join` puts them back together. :class:`EgoState` is the ego's row as the
odometry has it (no id, class or size). No ROS here (``ros/convert.py`` maps messages to these).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TrackRows:
    """``N`` agent rows (world frame).

    ids (N,) int64; classes (N,) int64; xy (N, 2); yaw (N,); velocity (N, 2); sizes (N, 2)
    [length, width]; all float arrays float64.
    """

    ids: np.ndarray
    classes: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    sizes: np.ndarray

    def __len__(self) -> int:
        return int(len(self.ids))

    def take(self, rows: np.ndarray) -> TrackRows:
        """The rows selected by an index or boolean array (always a plain :class:`TrackRows`)."""
        return TrackRows(
            np.asarray(self.ids)[rows],
            np.asarray(self.classes)[rows],
            np.asarray(self.xy, np.float64)[rows],
            np.asarray(self.yaw, np.float64)[rows],
            np.asarray(self.velocity, np.float64)[rows],
            np.asarray(self.sizes, np.float64)[rows],
        )

    @staticmethod
    def empty() -> TrackRows:
        z = np.zeros
        return TrackRows(z(0, np.int64), z(0, np.int64), z((0, 2)), z(0), z((0, 2)), z((0, 2)))


@dataclass
class EgoState:
    """The ego at one instant, world frame: position, heading and world-frame velocity."""

    x: float
    y: float
    yaw: float
    vx: float
    vy: float

    def is_finite(self) -> bool:
        return bool(np.isfinite([self.x, self.y, self.yaw, self.vx, self.vy]).all())


@dataclass(kw_only=True)
class WorldFrame(TrackRows):
    """Everything observed at one instant (one row per agent, the ego included).

    Produced by the simulator's continuous runs and the DLP/inD readers at the data's own rate
    (25 Hz); written to bags (tracks + ego odometry) and rebuilt from them.
    stamp: seconds; the columns of :class:`TrackRows`; ego_row: the ego's row.
    """

    stamp: float
    ego_row: int

    def __bool__(self) -> bool:
        return True  # a frame is a frame, even one without agents (not a container's truth)

    def ego_state(self) -> EgoState:
        e = self.ego_row
        return EgoState(
            float(self.xy[e][0]),
            float(self.xy[e][1]),
            float(self.yaw[e]),
            float(self.velocity[e][0]),
            float(self.velocity[e][1]),
        )

    def others(self) -> TrackRows:
        """Every row but the ego's: what a tracks message carries."""
        return self.take(np.arange(len(self.ids)) != self.ego_row)

    @classmethod
    def join(
        cls,
        stamp: float,
        ego: EgoState,
        others: TrackRows,
        ego_id: int,
        ego_class: int,
        ego_size: tuple[float, float],
    ) -> WorldFrame:
        """The frame of an ego state and the other agents' rows (the ego first)."""
        return cls(
            stamp=stamp,
            ids=np.concatenate([[ego_id], others.ids]).astype(np.int64),
            classes=np.concatenate([[ego_class], others.classes]).astype(np.int64),
            xy=np.vstack([[ego.x, ego.y], others.xy]),
            yaw=np.concatenate([[ego.yaw], others.yaw]),
            velocity=np.vstack([[ego.vx, ego.vy], others.velocity]),
            sizes=np.vstack([list(ego_size), others.sizes]),
            ego_row=0,
        )
