"""What keeps the node up and honest: every callback runs guarded (:func:`guarded`: an exception
is counted, never fatal), and the graph is watched for another node answering on the same
topics (:func:`check_duplicates`)."""

from __future__ import annotations

import functools

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node


def guarded(name: str, refuse: bool = False):
    """Every callback through this: an exception is caught, counted as ``<name>_callback_error``
    and logged (throttled), so no input can take the node down; numpy's floating-point warnings
    are silenced inside (absurd values are counted by the range and output checks instead).

    For methods of a node with ``_count(reason, message)``; ``refuse``: a parameter callback,
    whose failure refuses the change."""

    def wrap(fn):
        @functools.wraps(fn)
        def call(self, *args):
            try:
                with np.errstate(all="ignore"):
                    return fn(self, *args)
            except Exception as exc:
                if self.context.ok():
                    self._count(f"{name}_callback_error", f"{type(exc).__name__}: {str(exc)[:300]}")
                if refuse:
                    return SetParametersResult(successful=False, reason=f"{type(exc).__name__}: {exc}")
                return None

        return call

    return wrap


def check_duplicates(node: Node, previous: int) -> int:
    """Graph query: how many other nodes have ``node``'s name and namespace (both would answer
    on the same topics); a change from ``previous`` is logged. The node reports the count in its
    diagnostics (WARN)."""
    name, ns = node.get_name(), node.get_namespace()
    same = sum(1 for n, s in node.get_node_names_and_namespaces() if n == name and s == ns)
    others = max(same - 1, 0)
    if others != previous:
        fqn = ns.rstrip("/") + "/" + name
        if others:
            node.get_logger().warning(
                f"duplicate_node_name: {others} other node(s) named {fqn} in the graph; "
                "their outputs interleave with ours (rename one: --ros-args -r __node:=NAME)"
            )
        else:
            node.get_logger().info(f"no other node named {fqn} in the graph any more")
    return others
