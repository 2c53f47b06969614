# sensor_msgs/msg/Image on anchor/image (the same layout on secondary/image).
# An equirectangular panorama, width = 2 x height (CONVENTIONS 2); real ones are e.g. 1024x512.
# This one is 4x2 rgb8: left half red-ish, right half blue-ish. Encodings accepted: rgb8, bgr8, rgba8,
# bgra8, mono8, 8UC1/3/4, rgb16, bgr16, rgba16, bgra16, mono16, 16UC1/3, 32FC1; rows may be padded
# (step > width x bytes per pixel) and 16-bit data may be big-endian (is_bigendian: 1).
# Publish it with:  ros2 topic pub --once anchor/image sensor_msgs/msg/Image "$(cat anchor_image.yaml)"
header:
  stamp: {sec: 1700000000, nanosec: 0}
  frame_id: anchor_pano          # the anchor's pano frame: every output is expressed in it
height: 2
width: 4
encoding: rgb8
is_bigendian: 0
step: 12                         # bytes per row (>= width x 3)
data: [200, 40, 20, 200, 40, 20, 20, 60, 220, 20, 60, 220, 200, 40, 20, 200, 40, 20, 20, 60, 220, 20, 60, 220]
