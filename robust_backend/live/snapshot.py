"""The node's ~/save: the current graph as g2o, and the loop-closure decisions as JSON beside it.

Our own writer rather than ``gtsam.writeG2o``: the iSAM2 graph holds mode-specific factors
(switches, mixtures) that g2o cannot express. The file holds what a plain g2o tool needs to redo
the optimisation: every keyframe folded into iSAM2 with its current estimate, every odometry
edge and every loop closure among them (accepted or not; the JSON says which).
"""
from __future__ import annotations

import json
import os
import time
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..core.edges import Edge, gtsam_to_ros_order
from ..core.graph import Backend


def _upper(matrix: np.ndarray) -> List[float]:
    m = np.asarray(matrix, dtype=float)
    return [float(m[r, c]) for r in range(m.shape[0]) for c in range(r, m.shape[0])]


def _numbers(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def vertex_line(keyframe: int, pose: Any) -> str:
    if hasattr(pose, "theta"):
        return f"VERTEX_SE2 {keyframe} {_numbers([pose.x(), pose.y(), pose.theta()])}"
    t = np.asarray(pose.translation())
    q = pose.rotation().toQuaternion()
    return f"VERTEX_SE3:QUAT {keyframe} {_numbers([*t, q.x(), q.y(), q.z(), q.w()])}"


def edge_line(edge: Edge) -> str:
    """g2o edge; information in g2o order (2D: x, y, theta = GTSAM's; 3D: translation first)."""
    z = edge.measurement
    if edge.dim == 2:
        return f"EDGE_SE2 {edge.source} {edge.target} {_numbers([z.x(), z.y(), z.theta()] + _upper(edge.information))}"
    t = np.asarray(z.translation())
    q = z.rotation().toQuaternion()
    info = _upper(gtsam_to_ros_order(edge.information))
    return f"EDGE_SE3:QUAT {edge.source} {edge.target} {_numbers([*t, q.x(), q.y(), q.z(), q.w()] + info)}"


def g2o_text(backend: Backend) -> Tuple[str, List[int]]:
    """The g2o file, and the loop-closure indices written (in file order)."""
    poses = backend.poses()
    order = sorted(poses, key=backend.keyframe_ordinal.__getitem__)
    lines = [vertex_line(k, poses[k]) for k in order]
    lines += [edge_line(e) for e in backend.odometry]
    written = [i for i, lc in sorted(backend.loop_closures.items()) if lc.edge.source in poses and lc.edge.target in poses]
    lines += [edge_line(backend.loop_closures[i].edge) for i in written]
    if order:
        lines.append(f"FIX {order[0]}")
    return "\n".join(lines) + "\n", written


def decisions_document(backend: Backend, mode: str, written: List[int]) -> Dict[str, Any]:
    lcs = []
    for index, lc in sorted(backend.loop_closures.items()):
        d = backend.decisions.get(index)
        lcs.append({"index": index, "source": lc.edge.source, "target": lc.edge.target, "stamp": lc.edge.stamp,
                    "state": d.state.value if d else "pending", "weight": float(d.weight) if d else 0.0,
                    "in_graph": backend.in_graph(index), "in_g2o": index in written})
    return {"mode": mode, "dim": backend.dim, "keyframes": len(backend.poses()), "loop_closures": lcs}


def save(backend: Backend, mode: str, directory: str, stem: Optional[str] = None) -> Tuple[str, str]:
    """Write ``<stem>.g2o`` and ``<stem>.json`` into ``directory``; returns both paths."""
    os.makedirs(directory, exist_ok=True)
    stem = stem or time.strftime("graph_%Y%m%d_%H%M%S") + f"_{int(time.time() * 1000) % 1000:03d}"
    g2o_path = os.path.join(directory, stem + ".g2o")
    json_path = os.path.join(directory, stem + ".json")
    text, written = g2o_text(backend)
    with open(g2o_path, "w") as fh:
        fh.write(text)
    with open(json_path, "w") as fh:
        json.dump(decisions_document(backend, mode, written), fh, indent=1)
    return g2o_path, json_path


def default_output_dir() -> str:
    """$ROS_HOME/robust_backend (ROS_HOME defaults to ~/.ros, as for logs)."""
    home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return os.path.join(home, "robust_backend")
