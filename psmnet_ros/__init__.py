"""ROS 2 side of psmnet-ros: the node, the synchroniser, message conversion and bag replay.

The only package of the project that imports rclpy (in :mod:`psmnet_ros.node` alone); the
synchroniser, conversions and replay work without it.
"""
