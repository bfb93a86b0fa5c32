"""Where a trial's data comes from: a catalogue name, a synthetic world, a file, or a bag."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional

from msg_adapters import wire
from ..datasets.base import Dataset
from ..datasets.stream import Stream, robot_stream
from ..core.edges import Pose


def load_dataset(name: str, data_dir: Optional[str] = None, ground_truth: Optional[str] = None,
                 seed: int = 0) -> Dataset:
    """A synthetic world (`synthetic_grid`, `synthetic_ring`), a path, or a catalogue name."""
    from ..datasets import synthetic

    if name in synthetic.SYNTHETIC_NAMES:
        return synthetic.generate(name, seed=0)
    if os.path.isfile(name):
        from ..datasets.catalogue import load_file

        return load_file(name, ground_truth=ground_truth)
    from ..datasets.catalogue import load

    return load(name, data_dir)


def with_outliers(dataset: Dataset, count: int, policy: str, group_size: int, perfect: bool, seed: int) -> Dataset:
    if count <= 0:
        return dataset
    from ..datasets.outliers import inject

    return inject(dataset, count, policy=policy, group_size=group_size, perfect=perfect, seed=seed)


@dataclass
class TrialInput:
    """What a trial runs on, whether it came from a dataset (+ outliers) or from a bag."""

    name: str
    dim: int
    stream: Stream
    ground_truth: Optional[Mapping[int, Pose]]
    align: bool  # score as ATE after a rigid alignment (real sets)
    label: Dict[str, Any]  # outliers, policy, seed, group_size, as TrialResult records them


def trial_label(outliers: int, policy: str, seed: int, group_size: int) -> Dict[str, Any]:
    return {"outliers": outliers, "policy": policy if outliers else "", "seed": seed,
            "group_size": group_size if "group" in policy else 0}


def as_received(stream: Stream) -> Stream:
    """The stream as a node decodes it from messages (see :mod:`msg_adapters.wire`), so that
    scoring a dataset and scoring its bag feed iSAM2 the same bits."""
    return Stream([wire.round_trip_edge(e) for e in stream.edges], list(stream.false), dict(stream.keyframe_stamps))


def dataset_input(dataset: Dataset, outliers: int, policy: str, seed: int, group_size: int) -> TrialInput:
    """A dataset's robot stream, passed through the message encoding like a bag's."""
    ground_truth = wire.round_trip_poses(dataset.ground_truth) if dataset.ground_truth else dataset.ground_truth
    return TrialInput(dataset.name, dataset.dim, as_received(robot_stream(dataset)), ground_truth,
                      not dataset.ground_truth_in_graph_frame, trial_label(outliers, policy, seed, group_size))


def bag_input(path: str, dim: Optional[int] = None) -> TrialInput:
    """A `dataset_to_bag` bag: its stream, ground truth and recorded outlier settings."""
    from ..datasets.bag_source import read_bag

    bag = read_bag(path, dim)
    info = bag.info
    label = trial_label(int(info.get("outliers", sum(bag.stream.false))), str(info.get("policy", "random")),
                        int(info.get("seed", 0)), int(info.get("group_size", 0)))
    return TrialInput(bag.name, bag.dim, bag.stream, bag.ground_truth, not bag.ground_truth_in_graph_frame, label)
