"""Launch psmnet_node with config/psmnet_params.yaml (needs a full ROS 2 install: launch, launch_ros).

    ros2 launch psmnet_ros psmnet.launch.py [params_file:=my.yaml] [namespace:=robot1]
        [anchor_topic:=/cam_front/image] [secondary_topic:=/cam_back/image] [pose_topic:=/pose_guess]
        [dds_profile:=/path/to/profile.xml | dds_profile:='']

By default the node loads config/fastdds_large_images.xml (FASTRTPS_DEFAULT_PROFILES_FILE), the Fast DDS
profile under which camera-size raw images arrive over best-effort QoS. The camera driver's process needs
the same profile: start it from this launch file's environment, or export the variable for it too
(docs/ros.md, "Large images"). dds_profile:='' leaves the environment as it is.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, NotEqualsSubstitution
from launch_ros.actions import Node


def generate_launch_description():
    share = get_package_share_directory("psmnet_ros")
    default_params = os.path.join(share, "config", "psmnet_params.yaml")
    default_profile = os.path.join(share, "config", "fastdds_large_images.xml")
    args = [
        DeclareLaunchArgument("params_file", default_value=default_params),
        DeclareLaunchArgument("namespace", default_value=""),
        DeclareLaunchArgument("anchor_topic", default_value="anchor/image"),
        DeclareLaunchArgument("secondary_topic", default_value="secondary/image"),
        DeclareLaunchArgument("pose_topic", default_value="pose_guess"),
        DeclareLaunchArgument("use_sim_time", default_value="false"),
        DeclareLaunchArgument("dds_profile", default_value=default_profile,
                              description="Fast DDS XML profile for this launch's processes; '' = keep the environment"),
    ]
    # set before the node starts: Fast DDS reads the profile once, when the process creates its first participant
    profile = SetEnvironmentVariable("FASTRTPS_DEFAULT_PROFILES_FILE", LaunchConfiguration("dds_profile"),
                                     condition=IfCondition(NotEqualsSubstitution(LaunchConfiguration("dds_profile"), "")))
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
    return LaunchDescription(args + [profile, node])
