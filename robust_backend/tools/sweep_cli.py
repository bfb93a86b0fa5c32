"""`evaluate --protocol paper|quick ...` (a sweep) and `evaluate report RESULTS.jsonl` (its tables).

    evaluate --protocol quick --results benchmarks/results/quick.jsonl --report benchmarks/results
    evaluate --protocol paper --modes sc,mm --datasets manhattan --outliers-counts 0,100 --seeds 1-5
    evaluate --protocol paper --scheduler tcp://127.0.0.1:8786 --results paper.jsonl
    evaluate report benchmarks/results/quick.jsonl --output benchmarks/results
    evaluate compare a.jsonl b.jsonl      # same results, wall-clock fields aside?

A sweep appends one JSON line per finished trial to --results and skips the trials already
there, so re-running the same command resumes an interrupted sweep; when it ends the file is
rewritten sorted by trial key, so it does not depend on the order trials finished in.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from ..core.graph import BackendSettings
from .evaluate import add_settings_arguments, settings_from


def _csv(text: str) -> List[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _ints(text: str) -> List[int]:
    """``1,2,5`` or ``1-30`` or a mix."""
    out: List[int] = []
    for part in _csv(text):
        if "-" in part[1:]:
            lo, hi = part.split("-", 1) if not part.startswith("-") else (part, part)
            out.extend(range(int(lo), int(hi) + 1))
        else:
            out.append(int(part))
    return out


def _joined(values: Optional[List[List[Any]]]) -> Optional[List[Any]]:
    """Repeatable comma-list flags -> one list (None when not given)."""
    if not values:
        return None
    return [v for group in values for v in group]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The sweep's flags (selection flags take comma lists and may be repeated)."""
    from ..evaluation.sweep import PROTOCOLS

    p.add_argument("--protocol", required=True, choices=sorted(PROTOCOLS),
                   help="paper = the published protocol; quick = a subset for < 1 h on 2 cores")
    p.add_argument("--results", help="JSONL results file, appended to and resumed (default: <protocol>.jsonl)")
    p.add_argument("--report", metavar="DIR", help="write the tables and plots here when the sweep ends")
    p.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask distributed scheduler instead (tcp://host:port)")
    p.add_argument("--datasets", type=_csv, action="append", help="only these (bicocca = all 41 variants); "
                   "a name outside the protocol is added, with the outlier axes below")
    p.add_argument("--modes", type=_csv, action="append", help="robust modes (default: all)")
    p.add_argument("--policies", type=_csv, action="append", help="outlier policies (sets with injected outliers)")
    p.add_argument("--outliers-counts", "--outliers-list", dest="outliers_counts", type=_ints, action="append",
                   help="outlier counts, e.g. 0,100,1000 (sets with injected outliers)")
    p.add_argument("--seeds", type=_ints, action="append", help="outlier seeds, e.g. 1-30 or 1,2,3")
    p.add_argument("--group-size", type=int, default=10)
    p.add_argument("--no-perfect", dest="perfect", action="store_false",
                   help="noisy outlier measurements instead of exact identities (the paper used -p)")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE", help="mode parameter for every trial")
    add_settings_arguments(p)
    p.add_argument("--data", help="datasets directory (default: $ROBUST_BACKEND_DATA, else ../shared/datasets)")
    p.add_argument("--no-poses", dest="save_poses", action="store_false",
                   help="do not keep the first seed's trajectories (<results>.poses/) for the plots")
    p.add_argument("--no-stand-ins", dest="stand_ins", action="store_false",
                   help="do not replace absent benchmark sets by synthetic worlds (they fail instead)")
    p.add_argument("--dry-run", action="store_true", help="list the trials (JSON keys) and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _settings(args: argparse.Namespace) -> Dict[str, Any]:
    """The BackendSettings that differ from the defaults: they belong to every trial's key."""
    given = settings_from(args)
    return {k: v for k, v in given.items() if v != getattr(BackendSettings, k)}


def sweep_main(argv: Sequence[str]) -> int:
    from ..evaluation import sweep
    from .evaluate import parse_params

    p = argparse.ArgumentParser(prog="evaluate", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    add_arguments(p)
    args = p.parse_args(list(argv))
    try:
        specs = sweep.expand(sweep.PROTOCOLS[args.protocol], modes=_joined(args.modes),
                             datasets=_joined(args.datasets), policies=_joined(args.policies),
                             outliers=_joined(args.outliers_counts), seeds=_joined(args.seeds),
                             params=parse_params(args.param), settings=_settings(args),
                             group_size=args.group_size, perfect=args.perfect, data_dir=args.data,
                             keep_poses=args.save_poses, stand_ins=args.stand_ins,
                             warn=lambda msg: sys.stderr.write(msg + "\n"))
    except ValueError as err:
        raise SystemExit(f"evaluate: {err}")
    if args.dry_run:
        for s in specs:
            print(s.key.id)
        return 0
    results = Path(args.results or f"{args.protocol}.jsonl")
    summary = sweep.run_sweep(specs, results, workers=args.workers, scheduler=args.scheduler,
                              save_poses=args.save_poses, quiet=args.quiet)
    print(f"{summary.ran} trials run, {summary.skipped} already in {results}, {len(summary.failed)} failed "
          f"({summary.seconds:.0f} s)")
    if args.report:
        from ..evaluation.report import report

        files = report(results, args.report)
        print(f"report: {files[0]}")
    return 1 if summary.failed else 0


def report_main(argv: Sequence[str]) -> int:
    from ..evaluation.report import report

    p = argparse.ArgumentParser(prog="evaluate report", description="tables and plots of a sweep's results")
    p.add_argument("results", help="the sweep's JSONL file")
    p.add_argument("--output", "--out", dest="output", help="output directory (default: the results file's directory)")
    p.add_argument("--poses", help="saved trajectories (default: <results>.poses/ beside the file)")
    args = p.parse_args(list(argv))
    if not Path(args.results).is_file():
        raise SystemExit(f"evaluate report: no such file: {args.results}")
    files = report(args.results, args.output or str(Path(args.results).parent), args.poses)
    for f in files:
        print(f)
    return 0


def compare_main(argv: Sequence[str]) -> int:
    from ..evaluation.sweep import TIMING_FIELDS, diff_results

    p = argparse.ArgumentParser(prog="evaluate compare",
                                description=f"do two results files hold the same trials and results? "
                                            f"({', '.join(TIMING_FIELDS)} are wall clock and left out)")
    p.add_argument("a")
    p.add_argument("b")
    args = p.parse_args(list(argv))
    for f in (args.a, args.b):
        if not Path(f).is_file():
            raise SystemExit(f"evaluate compare: no such file: {f}")
    diffs = diff_results(args.a, args.b)
    for d in diffs:
        print(d)
    print("same results" if not diffs else f"{len(diffs)} differences")
    return 1 if diffs else 0


SUBCOMMANDS = {"report": report_main, "compare": compare_main}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """`report ...` -> the report, `compare A B` -> a comparison; anything else is a sweep."""
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] and argv[0] in SUBCOMMANDS:
        return SUBCOMMANDS[argv[0]](argv[1:])
    return sweep_main(argv)


def wants_sweep(argv: Sequence[str]) -> bool:
    """Whether `evaluate`'s arguments are for this module (see tools/evaluate.py)."""
    argv = list(argv)
    return (argv[:1] and argv[0] in SUBCOMMANDS) or any(a == "--protocol" or a.startswith("--protocol=")
                                                        for a in argv)


if __name__ == "__main__":
    sys.exit(main())
