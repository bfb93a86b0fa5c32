"""robust_backend: the robust back-end of pose-graph SLAM (iSAM2 + selectable outlier rejection).

`core/` is the back-end, `robust/` its outlier-rejection modes, `live/` the thin ROS 2 layer,
`datasets/`, `evaluation/` and `tools/` the offline side. The core (everything but
`live/node.py` and `tools/`) never imports rclpy, rosbags or matplotlib.
"""
