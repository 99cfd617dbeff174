"""A continuous simulation at the data's rate, for bags and live demos."""

from __future__ import annotations

from pdpp_ros.schema import MapPolylines, WorldFrame


def simulate_stream(
    seconds: float, seed: int, dlp_map: str | None = None, rate_hz: float = 25.0
) -> tuple[MapPolylines, list[WorldFrame]]:
    """``seconds`` of one simulated lot observed at ``rate_hz``: the static map and one
    :class:`WorldFrame` per tick (ego id 0; the ego picks a new goal whenever it arrives)."""
    from pdpp_ros.sim.scenario import stream

    if seconds <= 0 or rate_hz <= 0:
        raise ValueError(f"seconds ({seconds}) and rate_hz ({rate_hz}) must be positive")
    return stream(float(seconds), int(seed), dlp_map, float(rate_hz))
