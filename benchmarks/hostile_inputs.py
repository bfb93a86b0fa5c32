"""Hostile inputs per mode (issue 8): tried, accepted, refused, rolled back, crashed, corrupted (JSON).

The strategies of test/test_hostile.py run longer, every failure counted instead of stopping at
the first. Prints JSON: per mode the number of hostile
inputs tried, accepted, refused by reason, solver faults rolled back, and the number that crashed
(an exception other than a refusal), corrupted the estimate (not finite, out of bounds or missing
folded keyframes) or were miscounted. The last three must be 0.

    nice -n 10 .venv/bin/python benchmarks/hostile_inputs.py --examples 200 [--modes gauss sc] [--seed 1]
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))

from hypothesis import HealthCheck, given, seed, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import test_hostile as T  # noqa: E402
from robust_backend.robust import MODES  # noqa: E402

EXAMPLES: dict = {}  # the first failure messages of each kind (to reproduce)
SETTINGS = dict(deadline=None, database=None, suppress_health_check=list(HealthCheck))


def _count_failures(tally: Counter, fn) -> None:
    try:
        fn()
    except T.Corruption as err:
        tally["corrupted"] += 1
        EXAMPLES.setdefault("corrupted", []).append(str(err)[:300])
    except AssertionError:
        tally["miscounted"] += 1
    except Exception as err:  # noqa: BLE001 - that is the point
        tally["crashed"] += 1
        tally[f"crash.{type(err).__name__}"] += 1
        EXAMPLES.setdefault("crashed", []).append(f"{type(err).__name__}: {err}"[:300])


def graph_run(mode: str, examples: int, rng_seed: int) -> Counter:
    tally = T.TALLY.setdefault(mode, Counter())

    @seed(rng_seed)
    @settings(max_examples=examples, **SETTINGS)
    @given(T.hostile_session())
    def prop(session):
        edges, tail = session
        tally["sessions"] += 1
        _count_failures(tally, lambda: T.assert_session(mode, list(edges) + list(tail)))

    prop()
    return tally


def adapter_run(flavour: str, examples: int, rng_seed: int) -> Counter:
    if flavour == "rosbags":
        types = T.default_rosbags_types()
    else:
        from msg_adapters.types import rclpy_types

        types = rclpy_types()
    tally = T.TALLY.setdefault(f"adapters.{flavour}", Counter())

    @seed(rng_seed)
    @settings(max_examples=examples, **SETTINGS)
    @given(st.lists(T.odometry_fields(), min_size=1, max_size=6))
    def prop(fields):
        def body():
            backend = T.Backend(T.make_mode("gauss", 2), T.BackendSettings(dim=2, update_every=2))
            for k in range(4):
                backend.submit(T.Edge(k, k + 1, T.gtsam.Pose2(1.0, 0.0, 0.0), T.INFO, T.EdgeKind.ODOMETRY, float(k)))
            for f in fields:
                T.message_to_graph(types, f, backend, tally)
            backend.flush()
            T.check_estimate(backend)

        tally["sessions"] += 1
        _count_failures(tally, body)

    prop()
    return tally


def summary(tally: Counter) -> dict:
    return {
        "sessions": tally["sessions"], "inputs": tally["inputs"], "accepted": tally["accepted"],
        "refused": {k.split(".", 1)[1]: v for k, v in sorted(tally.items())
                    if k.startswith("rejected.") or k.startswith("adapter.")},
        "refused_by_adapter": sum(v for k, v in tally.items() if k.startswith("adapter.")),
        "solver_error_rolled_back": tally["solver_error"],
        "crashed": tally["crashed"], "corrupted": tally["corrupted"], "miscounted": tally["miscounted"],
        "crash_types": {k.split(".", 1)[1]: v for k, v in tally.items() if k.startswith("crash.")},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--examples", type=int, default=200, help="hypothesis examples (sessions) per mode")
    ap.add_argument("--modes", nargs="*", default=sorted(MODES))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-adapters", action="store_true")
    args = ap.parse_args(argv)
    logging.disable(logging.ERROR)  # solver faults log one line each; counted here instead
    out = {"examples_per_mode": args.examples, "seed": args.seed, "modes": {}, "adapters": {}}
    start = time.perf_counter()
    for mode in args.modes:
        t = time.perf_counter()
        out["modes"][mode] = {**summary(graph_run(mode, args.examples, args.seed)),
                              "seconds": round(time.perf_counter() - t, 1)}
    if not args.no_adapters:
        for flavour in ("rosbags", "rclpy"):
            t = time.perf_counter()
            out["adapters"][flavour] = {**summary(adapter_run(flavour, args.examples, args.seed)),
                                        "seconds": round(time.perf_counter() - t, 1)}
    out["seconds"] = round(time.perf_counter() - start, 1)
    bad = sum(v["crashed"] + v["corrupted"] + v["miscounted"] for part in ("modes", "adapters")
              for v in out[part].values())
    out["crashed_or_corrupted_total"] = bad
    out["failure_examples"] = {k: v[:5] for k, v in EXAMPLES.items()}
    print(json.dumps(out, indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
