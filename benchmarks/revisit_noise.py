"""Each closed revisit's own noise, with the truth of its members: why consensus reports it and does
not set its variance factor from it (JSON).

Runs consensus on a set (with outliers), then for every closed group spanning a long loop with at
least 3 members: the median of its (newest 40) members' pairwise cycle chi2 over the chi2 median
(the variance factor the group's cycles show; what ``Stats.revisit_noise`` takes the lower quartile of over
the first 25 groups), split by whether the group holds true loop closures, false ones or both.

    python benchmarks/revisit_noise.py SET OUTLIERS POLICY SEED

Session 20: sphere_bignoise 0: 43 true groups, median 73.6 (its optimum's factor 77); Manhattan +
1000 random seed 1: true 0.022 (optimum 0.023); Ring + 1000 random seed 1: 87 groups, all false,
median 353 (lowest 1.3); Ring + 1000 group seed 1: false median 18.6, the true one 0.24.
"""
from __future__ import annotations

import json
import os
import statistics
import sys
from typing import Dict, List

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from consensus_trace import sweep_trial  # noqa: E402  (the sweep's trial)

from robust_backend.core.graph import BackendSettings  # noqa: E402
from robust_backend.evaluation.run import run_stream  # noqa: E402
from robust_backend.robust import make_mode  # noqa: E402


def quartiles(values: List[float]) -> List[float]:
    return [round(q, 4) for q in statistics.quantiles(values, n=4)] if len(values) > 2 else [round(v, 4) for v in values]


def group_noise(name: str, outliers: int, policy: str, seed: int) -> Dict:
    trial = sweep_trial(name, outliers, policy, seed)
    mode = make_mode("consensus", trial.dim, {})
    run = run_stream(trial.stream, mode, BackendSettings(dim=trial.dim))
    ordinal_of = {index: ordinal for ordinal, index in run.index_of.items()}
    false = set(trial.stream.false_loop_closure_ordinals)
    rows = []
    for g in mode._groups:
        members = g.members[-40:]
        link = mode._links[members[0]]
        if len(members) < 3 or link.target - link.source <= mode.reach:
            continue
        rows.append((mode.group_factor(members), len(members), sum(ordinal_of.get(i) in false for i in members)))
    return {"set": name, "outliers": outliers, "policy": policy, "seed": seed, "groups": len(rows),
            "revisit_noise": mode.stats.revisit_noise,
            "true_groups": quartiles([f for f, n, k in rows if k == 0]),
            "false_groups": quartiles([f for f, n, k in rows if k == n]),
            "mixed_groups": quartiles([f for f, n, k in rows if 0 < k < n]),
            "lowest": [(round(f, 3), n, k) for f, n, k in sorted(rows)[:6]]}


def main(argv: List[str] | None = None) -> int:
    args = (argv if argv is not None else sys.argv[1:])
    if len(args) != 4:
        print(__doc__, file=sys.stderr)
        return 2
    print(json.dumps(group_noise(args[0], int(args[1]), args[2], int(args[3])), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
