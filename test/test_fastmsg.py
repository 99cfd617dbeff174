"""pdpp_ros.ros.fastmsg against the generated classes' own constructors: the same field values,
and through rclpy's serializer the same message back (bytes are not compared: the CDR
alignment padding after a string is not initialised), and the keyword fallback for a class the
fast path does not know."""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Pose, Quaternion
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker

from pdpp_ros.ros import fastmsg


def test_points_serialize_like_keyword_built_ones() -> None:
    xy = np.random.default_rng(0).normal(size=(50, 2)) * 30
    fast = fastmsg.points(Point, xy.tolist(), z=0.25)
    slow = [Point(x=float(x), y=float(y), z=0.25) for x, y in xy]
    assert fast == slow
    a, b = Marker(), Marker()
    a.points, b.points = fast, slow
    back = deserialize_message(serialize_message(a), Marker)
    assert back == b and len(back.points) == 50
    assert fastmsg.slots_match(Point, ("x", "y", "z"))  # the fast path ran, not the fallback
    p = fast[0]
    p.x = 1.5  # the objects stay normal messages
    assert p.x == 1.5 and p.y == float(xy[0, 1])


def test_planar_poses_serialize_like_keyword_built_ones() -> None:
    rng = np.random.default_rng(1)
    yaw = rng.uniform(-np.pi, np.pi, 20)
    rows = np.column_stack([rng.normal(size=(20, 2)), np.sin(yaw / 2), np.cos(yaw / 2)]).tolist()
    fast = fastmsg.planar_poses(Pose, Point, Quaternion, rows)
    slow = [
        Pose(position=Point(x=x, y=y, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=qz, w=qw))
        for x, y, qz, qw in rows
    ]
    assert fast == slow
    assert [deserialize_message(serialize_message(p), Pose) for p in fast] == slow


def test_unknown_classes_use_their_constructor() -> None:
    class Plain:
        def __init__(self, x: float, y: float, z: float) -> None:
            self.x, self.y, self.z = x, y, z

    out = fastmsg.points(Plain, [[1.0, 2.0]])
    assert isinstance(out[0], Plain) and (out[0].x, out[0].y, out[0].z) == (1.0, 2.0, 0.0)
    assert not fastmsg.slots_match(Plain, ("x", "y", "z"))
    # a field missing from the caller's list means the fast path would leave it unset
    assert not fastmsg.slots_match(Point, ("x", "y"))
