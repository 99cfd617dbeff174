"""The node's parameters: one typed table (name, default, range, description) and its validation.

Plain Python so the table is testable without a graph; ``node.py`` declares every entry as a
ROS parameter with a descriptor built from it, and checks a whole set of changes with
:func:`validate` before applying any (a bad value is refused, nothing is half-applied).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import Any

from pdpp_ros.ros.pipeline import PipelineConfig


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: Any
    description: str
    low: float | None = None  # inclusive range for numbers
    high: float | None = None
    read_only: bool = False


SPECS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "world_frame", "map", "The one fixed frame of every input and output; other frames are rejected."
    ),
    ParamSpec("ego_id", 0, "Track id published for the ego in the scene rows.", 0, 2**32 - 1),
    ParamSpec("ego_length", 4.6, "Ego length in metres (the odometry does not carry it).", 0.5, 30.0),
    ParamSpec("ego_width", 1.9, "Ego width in metres.", 0.3, 10.0),
    ParamSpec("model", "", "Checkpoint path; empty = the shipped models/pdpp_sim.pt (PDPP_MODEL overrides)."),
    ParamSpec("device", "cpu", "Torch device for inference: cpu, cuda, cuda:N or mps."),
    ParamSpec("max_agents", 16, "Agents per prediction, the ego included (nearest first).", 1, 256),
    ParamSpec("radius_m", 30.0, "Agents farther than this from the ego are left out (metres).", 1.0, 1000.0),
    ParamSpec("max_rate_hz", 2.5, "At most this many predictions per second of input stamps.", 0.05, 100.0),
    ParamSpec("stale_timeout_s", 2.0, "Agents unseen this long are dropped (seconds).", 0.05, 600.0),
    ParamSpec(
        "track_hold_s",
        0.5,
        "A track's last row is carried forward (constant velocity) this long to the prediction stamp.",
        0.0,
        5.0,
    ),
    ParamSpec(
        "max_tracked", 256, "Raw agents buffered per tracks message, nearest the ego first.", 1, 100000
    ),
    ParamSpec("torch_threads", 1, "Torch intra-op threads for inference (0 = torch's default).", 0, 256),
    ParamSpec(
        "max_query_poses", 32, "Planner queries with more poses than this are refused (counted).", 1, 1024
    ),
    ParamSpec("publish_scenes", 6, "Scenes published per intention (at most the model's K_scene).", 1, 64),
    ParamSpec("refine", False, "Apply the safety-guided denoiser at inference when the model has one."),
    ParamSpec(
        "model_retry_s", 5.0, "Seconds between attempts to load a missing or broken model.", 0.1, 3600.0
    ),
    ParamSpec("diagnostics_period_s", 1.0, "Seconds between /diagnostics messages.", 0.05, 60.0),
    ParamSpec("markers.enabled", True, "Publish ~/output/markers."),
    ParamSpec("markers.line_width", 0.15, "Width of the scene lines (metres).", 0.001, 10.0),
    ParamSpec("markers.point_size", 0.6, "Diameter of the intention spheres (metres).", 0.001, 20.0),
    ParamSpec(
        "markers.min_alpha", 0.15, "Alpha of the least likely intention (the most likely is 1).", 0.0, 1.0
    ),
)
SPEC_BY_NAME = {s.name: s for s in SPECS}
_DEVICE = re.compile(r"^(cpu|mps|cuda(:\d+)?)$")
_FRAME = re.compile(r"^[A-Za-z0-9_/][A-Za-z0-9_/.\-]*$")


def validate(values: dict[str, Any]) -> list[str]:
    """Every problem with ``values`` (name -> value), as messages; empty when all are usable."""
    errors = []
    for name, value in values.items():
        spec = SPEC_BY_NAME.get(name)
        if spec is None:
            continue  # not ours (use_sim_time and the like)
        want = type(spec.default)
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, want) or (want is int and isinstance(value, bool)):
            errors.append(f"{name}: expected {want.__name__}, got {type(value).__name__} {value!r}")
            continue
        if want in (int, float):
            if value != value:  # NaN
                errors.append(f"{name}: NaN is not allowed")
            elif spec.low is not None and not spec.low <= value <= spec.high:
                errors.append(f"{name}: {value} outside [{spec.low}, {spec.high}]")
    if "world_frame" in values and isinstance(values["world_frame"], str):
        if not _FRAME.match(values["world_frame"]):
            errors.append(f"world_frame: {values['world_frame']!r} is not a frame id")
    if "device" in values and isinstance(values["device"], str) and not _DEVICE.match(values["device"]):
        errors.append(f"device: {values['device']!r} is not one of cpu, cuda, cuda:N, mps")
    return errors


@dataclass
class NodeParams:
    """The parameters as typed values (defaults = :data:`SPECS`)."""

    world_frame: str = "map"
    ego_id: int = 0
    ego_length: float = 4.6
    ego_width: float = 1.9
    model: str = ""
    device: str = "cpu"
    max_agents: int = 16
    radius_m: float = 30.0
    max_rate_hz: float = 2.5
    stale_timeout_s: float = 2.0
    track_hold_s: float = 0.5
    max_tracked: int = 256
    torch_threads: int = 1
    max_query_poses: int = 32
    publish_scenes: int = 6
    refine: bool = False
    model_retry_s: float = 5.0
    diagnostics_period_s: float = 1.0
    markers_enabled: bool = True
    markers_line_width: float = 0.15
    markers_point_size: float = 0.6
    markers_min_alpha: float = 0.15

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> NodeParams:
        """From parameter names (``markers.enabled`` -> ``markers_enabled``); call :func:`validate` first."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for name, value in values.items():
            key = name.replace(".", "_")
            if key in fields:
                kwargs[key] = float(value) if isinstance(SPEC_BY_NAME[name].default, float) else value
        return cls(**kwargs)

    def pipeline_config(self) -> PipelineConfig:
        return PipelineConfig(
            ego_id=self.ego_id,
            ego_length=self.ego_length,
            ego_width=self.ego_width,
            max_agents=self.max_agents,
            radius_m=self.radius_m,
            max_rate_hz=self.max_rate_hz,
            stale_timeout_s=self.stale_timeout_s,
            track_hold_s=self.track_hold_s,
            max_tracked=self.max_tracked,
            publish_scenes=self.publish_scenes,
            refine=self.refine,
        )
