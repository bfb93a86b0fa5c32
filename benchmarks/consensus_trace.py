"""One `consensus` trial as the item-4 sweep runs it, with each loop closure's decisions traced to the
step that made them (agree, singles, sets, lone, conflict, audit, expire): prints JSON.

For finding why a cell fails: which step took a false loop closure, and what refused a true one.
It wraps the mode's own methods on this one instance (no change to the mode); the false / true
labels come from the stream, matched to the backend's loop-closure indices by edge.

    python benchmarks/consensus_trace.py SET OUTLIERS POLICY SEED [--param KEY=VALUE ...] [--show N]

e.g. ``python benchmarks/consensus_trace.py sphere2500 1000 group 3`` (session 18: three false
ones taken by ``_sets`` after a conflict revoked a true one).
"""
from __future__ import annotations

import argparse
import collections
import inspect
import json
import sys
import time
from typing import Any, Dict, List

from robust_backend.core.graph import BackendSettings
from robust_backend.evaluation.run import run_stream
from robust_backend.evaluation.sources import TrialInput, dataset_input, load_dataset, with_outliers
from robust_backend.evaluation.sweep import GROUP_SIZE
from robust_backend.robust import make_mode
from robust_backend.robust.base import State
from robust_backend.tools.evaluate import parse_params

STEPS = ("_agree", "_singles", "_sets", "_revisit", "_singles_final", "_runs_final", "_lone", "_lone_final", "_pairs_final", "_shared_final", "_conflict", "_audit", "_expire")


def _step_of(frames: List[inspect.FrameInfo]) -> str:
    """The innermost of the mode's decision steps on the stack (a conflict inside a set test counts
    as the conflict)."""
    for f in frames:
        if f.function in STEPS:
            return f.function.lstrip("_")
    return "?"


def sweep_trial(name: str, outliers: int, policy: str, seed: int, perfect: bool = True) -> TrialInput:
    """The set with outliers as the item-4 sweep makes them (groups of GROUP_SIZE; perfect identities
    unless ``perfect`` is False, as consensus_no_truth.py's)."""
    dataset = with_outliers(load_dataset(name), outliers, policy, GROUP_SIZE, perfect, seed)
    return dataset_input(dataset, outliers, policy, seed, GROUP_SIZE)


def trace(name: str, outliers: int, policy: str, seed: int, params: Dict[str, Any],
          perfect: bool = True) -> Dict[str, Any]:
    trial = sweep_trial(name, outliers, policy, seed, perfect)
    mode = make_mode("consensus", trial.dim, params)
    history: Dict[int, List[tuple]] = collections.defaultdict(list)
    original_set = mode._set

    def recorded_set(index: int, state: State) -> None:
        if mode._state.get(index) is not state:
            history[index].append((state.name.lower(), mode.chain.newest(), _step_of(inspect.stack()[1:8])))
        original_set(index, state)
    mode._set = recorded_set
    started = time.perf_counter()
    run = run_stream(trial.stream, mode, BackendSettings(dim=trial.dim), ground_truth=trial.ground_truth)
    ordinal_of = {index: ordinal for ordinal, index in run.index_of.items()}
    false = set(trial.stream.false_loop_closure_ordinals)
    accepted = {i for i, s in mode._state.items() if s is State.ACCEPTED}

    def row(index: int) -> Dict[str, Any]:
        link, group = mode._links[index], mode._group_of[index]
        return {"index": index, "ordinal": ordinal_of.get(index), "ends": [link.source, link.target],
                "group": group.id, "group_members": len(group.members), "group_accepted": len(group.accepted),
                "history": history.get(index, [])}
    false_accepted = [row(i) for i in sorted(accepted) if ordinal_of.get(i) in false]
    true_rejected = [row(i) for i in sorted(mode._state) if i not in accepted and ordinal_of.get(i) not in false]
    rmse = run.result.rmse_m if trial.ground_truth else None  # run_stream scored it
    last_step = collections.Counter(history[i][-1][2] for i in accepted if history.get(i))
    ever_accepted = [i for i, events in history.items() if any(e[0] == "accepted" for e in events)]
    timeline = sorted((keyframe, state, step, "false" if ordinal_of.get(i) in false else "true",
                       mode._links[i].source, mode._links[i].target)
                      for i in ever_accepted for state, keyframe, step in history[i])
    return {"set": name, "outliers": outliers, "policy": policy, "seed": seed, "params": params,
            "time_s": round(time.perf_counter() - started, 1), "rmse_m": rmse, "accepted": len(accepted),
            "accepted_by_step": dict(last_step), "stats": vars(mode.stats), "variance_factor": mode._scale,
            "false_accepted": false_accepted, "true_rejected": true_rejected,
            "timeline": [list(t) for t in timeline]}


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("set")
    p.add_argument("outliers", type=int)
    p.add_argument("policy")
    p.add_argument("seed", type=int)
    p.add_argument("--param", action="append", default=[], help="consensus parameter KEY=VALUE")
    p.add_argument("--show", type=int, default=30, help="list at most this many false accepted / true rejected")
    p.add_argument("--timeline", type=int, default=0,
                   help="list the first this many decisions on loop closures that were ever accepted "
                        "(keyframe, state, step, true / false, ends)")
    p.add_argument("--noisy", action="store_true",
                   help="outliers with noisy measurements (consensus_no_truth.py's) instead of perfect identities (the sweep's)")
    args = p.parse_args(argv)
    params = parse_params(args.param)
    out = trace(args.set, args.outliers, args.policy, args.seed, params, perfect=not args.noisy)
    for key in ("false_accepted", "true_rejected"):
        out[f"{key}_count"] = len(out[key])
        out[key] = out[key][:args.show]
    out["timeline"] = out["timeline"][:args.timeline]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
