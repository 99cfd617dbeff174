"""Simulated parking lot with reactive agents: layouts, behaviours, counterfactual rollouts.

Public API (imported lazily so that ``import pdpp_ros.sim`` stays light):
``generate_samples``, ``write_dataset``, ``simulate_stream``.
"""

from __future__ import annotations

__all__ = ["generate_samples", "write_dataset", "simulate_stream"]


def __getattr__(name: str):
    if name in ("generate_samples", "write_dataset"):
        from pdpp_ros.sim import dataset

        return getattr(dataset, name)
    if name == "simulate_stream":
        from pdpp_ros.sim.stream import simulate_stream

        return simulate_stream
    raise AttributeError(f"module 'pdpp_ros.sim' has no attribute {name!r}")
