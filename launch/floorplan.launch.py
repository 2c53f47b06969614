"""Launch psmnet_floorplan_node (needs a full ROS 2 install: launch, launch_ros).

    ros2 launch psmnet_ros floorplan.launch.py [params_file:=my.yaml] [namespace:=robot1]
        [image_topic:=/cam_360/image] [odom_topic:=/odom] [image_transport:=raw|compressed]
        [odom_type:=odometry|pose_stamped] [keyframe_distance:=1.0] [keyframe_turn_deg:=30.0]
        [geojson_path:=floorplan.geojson] [dds_profile:=/path/to/profile.xml | dds_profile:='']

params_file (default none) holds any other parameter (docs/floorplan.md, "The node"), under the node's name
``psmnet_floorplan``; the arguments above override it. As psmnet.launch.py, the node loads
config/fastdds_large_images.xml (FASTRTPS_DEFAULT_PROFILES_FILE) so that camera-size raw panoramas arrive over
best-effort QoS; dds_profile:='' leaves the environment as it is.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, NotEqualsSubstitution
from launch_ros.actions import Node

# launch argument -> (default, parameter type)
NODE_ARGUMENTS = {
    "image_transport": ("raw", str),
    "odom_type": ("odometry", str),
    "keyframe_distance": ("1.0", float),
    "keyframe_turn_deg": ("30.0", float),
    "geojson_path": ("floorplan.geojson", str),
}


def _node(context, *args, **kwargs):
    def value(name):
        return LaunchConfiguration(name).perform(context)

    params = [{name: kind(value(name)) for name, (_, kind) in NODE_ARGUMENTS.items()}]
    params[0]["use_sim_time"] = value("use_sim_time").lower() in ("1", "true", "yes")
    if value("params_file"):
        params.insert(0, value("params_file"))  # the launch arguments come later and win
    image = value("image_topic")
    return [Node(
        package="psmnet_ros",
        executable="psmnet_floorplan_node",
        name="psmnet_floorplan",
        namespace=value("namespace"),
        output="screen",
        parameters=params,
        # the compressed transport subscribes to <topic>/compressed: remap the base name
        remappings=[("panorama/image", image), ("panorama/image/compressed", image + "/compressed"),
                    ("odom", value("odom_topic"))],
    )]


def generate_launch_description():
    share = get_package_share_directory("psmnet_ros")
    default_profile = os.path.join(share, "config", "fastdds_large_images.xml")
    args = [
        DeclareLaunchArgument("params_file", default_value="", description="YAML parameters; '' = none"),
        DeclareLaunchArgument("namespace", default_value=""),
        DeclareLaunchArgument("image_topic", default_value="panorama/image"),
        DeclareLaunchArgument("odom_topic", default_value="odom"),
        DeclareLaunchArgument("use_sim_time", default_value="false"),
        DeclareLaunchArgument("dds_profile", default_value=default_profile,
                              description="Fast DDS XML profile for this launch's processes; '' = keep the environment"),
    ] + [DeclareLaunchArgument(name, default_value=default) for name, (default, _) in NODE_ARGUMENTS.items()]
    profile = SetEnvironmentVariable("FASTRTPS_DEFAULT_PROFILES_FILE", LaunchConfiguration("dds_profile"),
                                     condition=IfCondition(NotEqualsSubstitution(LaunchConfiguration("dds_profile"), "")))
    return LaunchDescription(args + [profile, OpaqueFunction(function=_node)])
