"""Launch psmnet_node with config/psmnet_params.yaml (needs a full ROS 2 install: launch, launch_ros).

    ros2 launch psmnet_ros psmnet.launch.py [params_file:=my.yaml] [namespace:=robot1]
        [anchor_topic:=/cam_front/image] [secondary_topic:=/cam_back/image] [pose_topic:=/pose_guess]
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("psmnet_ros"), "config", "psmnet_params.yaml")
    args = [
        DeclareLaunchArgument("params_file", default_value=default_params),
        DeclareLaunchArgument("namespace", default_value=""),
        DeclareLaunchArgument("anchor_topic", default_value="anchor/image"),
        DeclareLaunchArgument("secondary_topic", default_value="secondary/image"),
        DeclareLaunchArgument("pose_topic", default_value="pose_guess"),
        DeclareLaunchArgument("use_sim_time", default_value="false"),
    ]
    node = Node(
        package="psmnet_ros",
        executable="psmnet_node",
        name="psmnet",
        namespace=LaunchConfiguration("namespace"),
        output="screen",
        parameters=[LaunchConfiguration("params_file"), {"use_sim_time": LaunchConfiguration("use_sim_time")}],
        # the compressed transport subscribes to <topic>/compressed: remap the base names
        remappings=[
            ("anchor/image", LaunchConfiguration("anchor_topic")),
            ("anchor/image/compressed", [LaunchConfiguration("anchor_topic"), "/compressed"]),
            ("secondary/image", LaunchConfiguration("secondary_topic")),
            ("secondary/image/compressed", [LaunchConfiguration("secondary_topic"), "/compressed"]),
            ("pose_guess", LaunchConfiguration("pose_topic")),
        ],
    )
    return LaunchDescription(args + [node])
