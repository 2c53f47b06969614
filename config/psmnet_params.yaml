# Parameters of psmnet_node (ros2 run psmnet_ros psmnet_node --ros-args --params-file psmnet_params.yaml).
# Read-only ones are fixed at start-up; the others can be changed with `ros2 param set`.
/**/psmnet:                         # the node named psmnet, in any namespace
  ros__parameters:
    checkpoint: ""                  # model .pt; empty = the shipped default model (read-only)
    device: cpu                     # cpu | cuda | cuda:N; CUDA falls back to cpu with a warning (read-only)
    camera_height: 1.6              # metres above the floor, both cameras [0.05, 10]
    sync_slop: 0.05                 # s; the stamps of a triple must spread less than this
    sync_queue_size: 10             # messages kept per input while waiting for a match [1, 1000]
    image_transport: raw            # raw (sensor_msgs/Image) | compressed (<base>/compressed) (read-only)
    qos_reliability: best_effort    # input subscriptions; camera drivers publish best_effort (read-only)
    qos_depth: 5                    # input history depth (read-only)
    mask_threshold: 0.6             # probability above which a top-down pixel is floor, (0, 1) (read-only)
    single_view_blend: 0.5          # share of the single-view floors in the map the layout is read from; 0 = PSMNet alone (read-only)
    single_view_checkpoint: ""      # single-view model .pt for the blend; empty = the shipped one (read-only)
    mirror_tta: true                # also run on the mirrored panoramas, floor maps averaged; ~2x network time (read-only)
    polygon_method: mostly_manhattan  # mostly_manhattan | douglas_peucker (read-only)
    manhattan_threshold_deg: 10.0   # layout edges within this of the main directions are snapped (read-only)
    pose_refinement: sp2+align      # none | sp2 | sp2+align (geometric alignment after the network) (read-only)
    yaw_from_lines: true            # the yaw modulo 90 deg from both images' wall lines (docs/pose_align.md) (read-only)
    boundary_snap: false            # the registered floor boundaries placed on the images' edges (docs/pose_align.md) (read-only)
    two_way: true                   # a second pass with B as anchor, layouts past A's ~9 m view (read-only)
    backend: torch                  # torch | onnxruntime (the psmnet-export graphs, CPU) (read-only)
    onnx_dir: ""                    # psmnet-export folder for onnxruntime; "" = exported once into a cache (read-only)
    max_tilt_deg: 5.0               # pose guesses tilted more than this are refused as non-planar
    publish_marker: true            # also publish ~/layout_marker (LINE_STRIP) for RViz / Foxglove
    marker_color: [0.1, 0.9, 0.2, 1.0]   # r, g, b, a in [0, 1], a > 0
    marker_width: 0.03              # metres
    diagnostics_period: 1.0         # s between /diagnostics messages (read-only)
    warn_throttle: 5.0              # s between repeated warnings of the same kind
    autostart: true                 # configure + activate at start-up; false = wait for lifecycle commands
    max_image_pixels: 33554432      # largest width x height accepted (8192 x 4096); larger images are refused
                                    # from their header before anything is decoded or copied
    min_image_rows: 64              # smallest panorama height; the model needs 64 rows
    max_pose_translation_m: 100.0   # pose guesses farther than this from the anchor are refused (a wrong unit?)
    max_future_stamp_s: 10.0        # inputs stamped further ahead of the node clock are refused; 0 = no check
    partner_timeout_s: 3.0          # warn when one input arrives and a partner sent nothing for this long (s)
