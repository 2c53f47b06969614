"""psmnet_core: everything of psmnet-ros that is not ROS (geometry, model, data, training, evaluation).

It never imports rclpy.
"""
__version__ = "0.1.0"
