"""Where a trial's data comes from: a catalogue name, a synthetic world, or a file."""
from __future__ import annotations

import os
from typing import Optional

from ..datasets.base import Dataset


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
