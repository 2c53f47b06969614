# sensor_msgs/msg/CompressedImage on secondary/image/compressed (used when image_transport is
# 'compressed'; the same layout on anchor/image/compressed). Cameras usually send format 'jpeg';
# any format OpenCV decodes works, and an empty format is accepted. This one is a 4x2 PNG
# (the same size as anchor_image.yaml, as a pair must be).
# Publish it with:
#   ros2 topic pub --once secondary/image/compressed sensor_msgs/msg/CompressedImage "$(cat secondary_image_compressed.yaml)"
header:
  stamp: {sec: 1700000000, nanosec: 4000000}   # within sync_slop (0.05 s) of the anchor's stamp
  frame_id: secondary_pano
format: png
data: [137, 80, 78, 71, 13, 10, 26, 10, 0, 0, 0, 13, 73, 72, 68, 82, 0, 0, 0, 4, 0, 0, 0, 2, 8, 2, 0, 0, 0, 240, 202, 234, 52, 0, 0, 0, 21, 73, 68, 65, 84, 8, 29, 99, 20, 177, 185, 195, 0, 3, 140, 34, 54, 119, 24, 96, 0, 0, 39, 181, 2, 91, 169, 37, 39, 75, 0, 0, 0, 0, 73, 69, 78, 68, 174, 66, 96, 130]
