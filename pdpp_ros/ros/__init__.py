"""The ROS edge: message conversion, history buffers, the node, bags and replay."""
