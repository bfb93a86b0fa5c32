"""The published numbers, to print beside ours.

Transcribed from Sünderhauf & Protzel, "Switchable Constraints vs. Max-Mixture Models vs. RRR -
A Comparison of Three Approaches to Robust Pose Graph SLAM", ICRA 2013
(``shared/reference/000_eee95ad143523da0.txt``): Table III (RMSE in metres and mean time in
seconds; ``None`` where the paper prints "-", i.e. a single trial) and Table IV (mean precision /
recall in percent; SC at each trial's max-F point). Table IV's text extraction repeats the City10000
cells in the Manhattan row; the Manhattan values are the first three pairs.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

#: Table III, "Evaluation results": group -> mode -> (median, mean, max RMSE [m], mean time [s]).
TABLE_III: Dict[str, Dict[str, Tuple[Optional[float], float, Optional[float], float]]] = {
    "Manhattan": {"sc": (1.16, 1.36, 26.42, 9.7), "mm": (1.18, 1.49, 38.28, 13.9),
                  "rrr": (7.38, 11.64, 37.40, 9.8)},
    "City10000": {"sc": (0.063, 0.063, 0.063, 38.8), "mm": (0.058, 0.251, 64.18, 47.7),
                  "rrr": (0.94, 1.60, 5.11, 523.3)},
    "Ring": {"sc": (None, 4.39, None, 0.07), "mm": (None, 15.06, None, 0.12), "rrr": (None, 5.21, None, 0.19)},
    "RingCity": {"sc": (None, 1.82, None, 0.41), "mm": (None, 41.13, None, 2.0), "rrr": (None, 4.18, None, 54.0)},
    "Bovisa-04": {"sc": (None, 2.39, None, 1.1), "mm": (None, 11.81, None, 1.4), "rrr": (None, 3.01, None, 5.9)},
    "Bovisa-06": {"sc": (None, 9.38, None, 1.1), "mm": (None, 7.67, None, 1.4), "rrr": (None, 3.95, None, 2.9)},
    "Bicocca": {"sc": (2.73, 2.67, 2.98, 0.8), "mm": (3.93, 3.92, 5.59, 1.1), "rrr": (1.10, 1.64, 2.96, 2.29)},
}

#: Table III's last column: the mode with the lowest mean RMSE.
TABLE_III_BEST: Dict[str, str] = {
    "Manhattan": "sc", "City10000": "sc", "Ring": "sc", "RingCity": "sc",
    "Bovisa-04": "sc", "Bovisa-06": "rrr", "Bicocca": "rrr",
}

#: Table IV, "Comparison of mean precision / recall [%]": group -> mode -> (precision, recall).
TABLE_IV: Dict[str, Dict[str, Tuple[float, float]]] = {
    "Manhattan": {"sc": (99.69, 99.54), "mm": (98.98, 98.71), "rrr": (29.17, 96.57)},
    "City10000": {"sc": (100.0, 99.99), "mm": (99.19, 99.94), "rrr": (8.54, 97.15)},
}

#: How a dataset name of the catalogue maps to a row of the tables.
GROUPS: Dict[str, str] = {
    "manhattan": "Manhattan", "city10000": "City10000", "ring": "Ring", "ringcity": "RingCity",
    "bovisa04": "Bovisa-04", "bovisa06": "Bovisa-06",
}
ROW_ORDER: Tuple[str, ...] = ("Manhattan", "City10000", "Ring", "RingCity", "Bovisa-04", "Bovisa-06", "Bicocca")


def group_of(dataset: str) -> str:
    """The paper's row for a dataset (all 41 Bicocca variants are one row); else the name itself."""
    if dataset.lower().startswith("bicocca/"):
        return "Bicocca"
    return GROUPS.get(dataset.lower(), dataset)
