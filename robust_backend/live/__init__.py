"""The live layer: the ROS 2 node (`node.py`, the only module importing rclpy) and what it drives.

`live.py` folds a live stream into the core back-end (reordering, holds, flushes), `persist.py`
and `snapshot.py` save and restore its state, `parameters.py` declares the node's parameters
(`python -m robust_backend.live.parameters --readme docs/parameters.md` writes their table).
"""
