"""Restart without loss (issue 8): the node's state on disk, written atomically, and the way back.

The file (``persist_path``, JSON) holds every edge the graph accepted, in the order it accepted
them, with stamps and exact floats (JSON writes ``repr`` floats, which read back bit for bit), the
refusal counters, the loop-closure decisions (:func:`snapshot.decisions_document`) and, for a
plain g2o tool, the graph (:func:`snapshot.g2o_text`, also written beside it as ``<stem>.g2o``).
Each file is written to a temporary file in the same directory, flushed, fsynced and moved into
place with ``os.replace``: a reader (or a restart after SIGKILL) sees the old file or the new one,
never half of one.

Restoring replays the edges through a fresh Backend (via :class:`LiveGraph`, so the node's
keyframe order is rebuilt too), folding each group as soon as it is complete, exactly as an
uninterrupted run folds it: the restarted graph is the graph the killed node had (its incomplete
last group stays queued), and edges sent again after the restart are refused as ``duplicate``.
The cost is that of an offline run over the persisted edges.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
import time
from typing import Any, Dict, List, Mapping, Optional, Tuple

import gtsam
import numpy as np

from ..core.edges import Edge, EdgeKind
from ..core.graph import Backend
from . import snapshot
from .live import LiveGraph

FORMAT = "robust_backend/persist"
VERSION = 1
_KIND = {EdgeKind.ODOMETRY: "o", EdgeKind.LOOP_CLOSURE: "l"}
_KIND_BACK = {v: k for k, v in _KIND.items()}


class PersistError(ValueError):
    """A file that is not a persisted graph this node can start from."""


# ------------------------------------------------------------------ encoding
def edge_record(edge: Edge) -> List[Any]:
    """[kind, source, target, stamp, measurement, information (row-major)]; 2D measurement
    (x, y, cos, sin) and 3D the top 3x4 of the pose matrix: what Rot2 / Rot3 store, so exact."""
    z = edge.measurement
    if isinstance(z, gtsam.Pose2):
        r = z.rotation()
        measurement = [float(z.x()), float(z.y()), float(r.c()), float(r.s())]
    else:
        measurement = [float(v) for v in np.asarray(z.matrix())[:3, :].ravel()]
    info = [float(v) for v in np.asarray(edge.information, dtype=float).ravel()]
    return [_KIND[edge.kind], int(edge.source), int(edge.target), float(edge.stamp), measurement, info]


def edge_from_record(record: List[Any]) -> Edge:
    kind, source, target, stamp, measurement, info = record
    m = [float(v) for v in measurement]
    if len(m) == 4:
        pose = gtsam.Pose2(gtsam.Rot2.fromCosSin(m[2], m[3]), np.array(m[:2]))
        n = 3
    elif len(m) == 12:
        matrix = np.vstack([np.reshape(m, (3, 4)), [0.0, 0.0, 0.0, 1.0]])
        pose = gtsam.Pose3(matrix)
        n = 6
    else:
        raise PersistError(f"edge record with {len(m)} measurement numbers")
    information = np.reshape(np.asarray(info, dtype=float), (n, n))
    return Edge(int(source), int(target), pose, information, _KIND_BACK[kind], float(stamp))


def document(backend: Backend, mode: str, counters: Optional[Mapping[str, int]] = None,
             include_g2o: bool = True) -> Dict[str, Any]:
    """Everything a restart needs (call it with the Backend quiet, e.g. under the node's lock)."""
    text, written = snapshot.g2o_text(backend) if include_g2o else ("", [])
    decisions = snapshot.decisions_document(backend, mode, written)
    return {
        "format": FORMAT, "version": VERSION, "written": time.time(), "mode": mode, "dim": backend.dim,
        "update_every": backend.settings.update_every,
        "edges": [edge_record(e) for e in backend.arrivals],
        "folded_keyframes": len(backend.poses()), "queued_edges": backend.pending(),
        "backend_counters": {k: int(v) for k, v in backend.rejected.items()},
        "node_counters": {k: int(v) for k, v in (counters or {}).items()},
        "decisions": decisions["loop_closures"],
        "g2o": text,
    }


# ------------------------------------------------------------------ files
def atomic_write(path: str, text: str) -> None:
    """Write ``text`` to ``path`` atomically: a temporary file beside it, fsync, os.replace."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    try:  # make the rename itself durable
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def g2o_path_of(path: str) -> str:
    stem, _ = os.path.splitext(path)
    return stem + ".g2o"


def write(path: str, doc: Dict[str, Any]) -> Tuple[str, str]:
    """The g2o beside ``path`` (``<stem>.g2o``), then the JSON itself; both atomic. Returns both paths."""
    g2o = g2o_path_of(path)
    if doc.get("g2o"):
        atomic_write(g2o, doc["g2o"])
    atomic_write(path, json.dumps(doc, separators=(",", ":")))
    return path, g2o


def read(path: str) -> Dict[str, Any]:
    """The document of a persisted graph; PersistError when it is not one."""
    try:
        with open(path) as fh:
            doc = json.load(fh)
    except (OSError, ValueError) as err:
        raise PersistError(f"cannot read {path}: {err}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise PersistError(f"{path} is not a {FORMAT} v{VERSION} file")
    return doc


# ------------------------------------------------------------------ restore
def restore(live: LiveGraph, doc: Dict[str, Any]) -> Dict[str, int]:
    """Replay a persisted document into an empty LiveGraph (and its Backend).

    Returns {"edges": replayed, "refused": refused on replay (0 for a file this node wrote),
    "keyframes": folded keyframes}. The counters of the killed run are put back.
    """
    backend = live.backend
    if int(doc.get("dim", backend.dim)) != backend.dim:
        raise PersistError(f"the file holds a {doc.get('dim')}D graph, this node is {backend.dim}D")
    edges = [edge_from_record(r) for r in doc.get("edges", [])]
    refused = 0
    now = time.monotonic()
    for edge in edges:
        refused += len(live.offer(edge, now))
        while backend.complete_groups():
            result = live.fold(math.inf)  # settled by construction: fold what is complete, nothing else
            if result.action is None or result.error:
                break
    backend.rejected.clear()
    backend.rejected.update({k: int(v) for k, v in doc.get("backend_counters", {}).items()})
    return {"edges": len(edges), "refused": refused, "keyframes": len(backend.poses())}
