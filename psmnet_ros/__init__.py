"""ROS 2 side of psmnet-ros: the node, the synchroniser, message conversion and bag replay.

The only package of the project that imports rclpy (in its two nodes alone, :mod:`psmnet_ros.node` and
:mod:`psmnet_ros.floorplan_node`); the synchroniser, conversions, replay and bag reading work without it.
"""
