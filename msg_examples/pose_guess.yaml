# geometry_msgs/msg/PoseStamped on pose_guess: the rough pose of the secondary panorama's frame in
# the anchor's (CONVENTIONS 3), metres and radians. header.frame_id must be the anchor image's
# frame_id. Only x, y and the yaw of the orientation are used; z, roll and pitch are ignored (logged
# once), and a guess tilted by more than max_tilt_deg (5 deg) is refused as non-planar.
# Publish it with:  ros2 topic pub --once pose_guess geometry_msgs/msg/PoseStamped "$(cat pose_guess.yaml)"
header:
  stamp: {sec: 1700000000, nanosec: 2000000}
  frame_id: anchor_pano
pose:
  position: {x: 2.1, y: -0.4, z: 0.0}
  orientation: {x: 0.0, y: 0.0, z: 0.247404, w: 0.968912}   # yaw = 0.5 rad about +z
