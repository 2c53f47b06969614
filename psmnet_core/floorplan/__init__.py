"""Floor plans from a whole tour: many panoramas, one consistent map (docs/floorplan.md).

    tour.py     the Tour, its readers (tour JSONL, ZInD tour folder) and the seeded odometry-drift model
    pairs.py    which panoramas are paired
    graph.py    the pose graph (GTSAM): odometry, robust pair factors, Levenberg-Marquardt
    rooms.py    pair layouts placed in the map, grouped into rooms, merged and made mostly Manhattan
    metrics.py  trajectory error and floor-plan IoU
    output.py   GeoJSON, poses JSONL and the picture
    cli.py      psmnet-floorplan
"""
