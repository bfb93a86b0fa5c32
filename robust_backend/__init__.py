"""robust_backend: the robust back-end of pose-graph SLAM (iSAM2 + selectable outlier rejection).

The core (everything but `node.py` and `tools/`) never imports rclpy, rosbags or matplotlib.
"""
