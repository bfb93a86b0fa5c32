"""`make bags`: the bags of bags/README.md, each made once (an existing bag is left alone).

    python -m robust_backend.tools.make_bags [BAGS_DIR] [--data DIR]

The synthetic grid always; ring and manhattan when they are in the data directory.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional, Tuple

from . import dataset_to_bag

OUTLIER_ARGS = ["--outliers", "100", "--policy", "random", "--seed", "1"]
#: (source, bag name, required): a required source must be there
RECIPES: Tuple[Tuple[str, str, bool], ...] = (
    ("synthetic_grid", "synthetic_grid_random100", True),
    ("ring", "ring_random100", False),
    ("manhattan", "manhattan_random100", False),
)


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="make_bags", description=__doc__.splitlines()[0])
    p.add_argument("bags_dir", nargs="?", default="bags")
    p.add_argument("--data", help="datasets directory (default: $ROBUST_BACKEND_DATA, else ../shared/datasets)")
    args = p.parse_args(argv)
    status = 0
    for source, name, required in RECIPES:
        out = os.path.join(args.bags_dir, name)
        if os.path.exists(os.path.join(out, "metadata.yaml")):
            print(f"make_bags: {out} is up to date")
            continue
        cmd = [source, out, *OUTLIER_ARGS, *(["--data", args.data] if args.data else [])]
        status |= dataset_to_bag.main(cmd if required else cmd + ["--skip-missing"])
    return status


if __name__ == "__main__":
    sys.exit(main())
