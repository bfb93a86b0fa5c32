"""The core back-end: edges, the incremental iSAM2 graph (`graph.py`), its passes and restarts.

`edges.py` holds the core types, `graph.py` the :class:`~.graph.Backend`, `passes.py` the iSAM2
passes and solver-fault checks, `final_restart.py` the end-of-stream restart from odometry in a
child process (`child.py`). Nothing here imports rclpy.
"""
