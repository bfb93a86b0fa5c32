"""`evaluate`: run the incremental back-end offline over a dataset (or a bag) and score it.

    evaluate --dataset manhattan --mode sc --outliers 100 --policy random --seed 1 --json out.json

Sweeps (many trials, parallel, resumable) and their reports: see robust_backend/tools/sweep_cli.py.

    evaluate --protocol quick --results quick.jsonl --report out/   [--workers N | --scheduler ADDRESS]
    evaluate report quick.jsonl --output out/
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from typing import Any, Dict, List, Optional

from ..core.graph import BackendSettings
from ..robust import MODES


def _value(text: str) -> Any:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def parse_params(items: List[str]) -> Dict[str, Any]:
    """`--param sc.xi=1.0 --param mm.scale=1e-7` -> {"sc.xi": 1.0, "mm.scale": 1e-7}."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SystemExit(f"evaluate: --param wants KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        out[key.strip()] = _value(value.strip())
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="evaluate", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="sweeps: evaluate --protocol paper|quick ... (evaluate --protocol quick --help); "
                                       "reports: evaluate report RESULTS.jsonl [--output DIR]")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--dataset", default="synthetic_grid",
                     help="catalogue name (manhattan, ring, bicocca/0.500, ...), synthetic_grid / synthetic_ring, or a g2o/TORO/iSAM file")
    src.add_argument("--bag", metavar="DIR", help="a bag written by dataset_to_bag (it holds its outliers and ground truth)")
    p.add_argument("--ground-truth", help="ground-truth poses for a --dataset FILE")
    p.add_argument("--data", help="datasets directory (default: $ROBUST_BACKEND_DATA, else ../shared/datasets)")
    p.add_argument("--mode", action="append", help=f"robust mode, repeatable ({', '.join(sorted(MODES))}); default gauss")
    p.add_argument("--outliers", type=int, default=0, help="number of false loop closures to inject")
    p.add_argument("--policy", default="random", help="random | local | group | localgroup")
    p.add_argument("--group-size", type=int, default=10)
    p.add_argument("--perfect", action="store_true", help="injected outliers are exact identities")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dim", type=int, choices=(2, 3), help="default: the dataset's")
    add_settings_arguments(p)
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE", help="mode parameter, e.g. sc.xi=1.0")
    p.add_argument("--json", help="write the result(s) as JSON (one object, or a list for several modes)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def _progress(label: str, quiet: bool):
    """A progress bar on a terminal; a line every 25 % when stderr is a file or a pipe."""
    if quiet:
        return None
    tty = sys.stderr.isatty()
    step = 1 if tty else 25
    state = {"last": -1}

    def show(done: int, total: int) -> None:
        pct = int(100 * done / max(total, 1))
        if pct // step == state["last"] // step and pct < 100:
            return
        if pct == state["last"]:
            return
        state["last"] = pct
        bar = "#" * (pct // 4)
        end = "" if tty and done < total else "\n"
        start = "\r" if tty else ""
        sys.stderr.write(f"{start}{label:<24} [{bar:<25}] {pct:3d}% ({done}/{total} edges){end}")
        sys.stderr.flush()

    return show


def print_table(results: List[Dict[str, Any]]) -> None:
    cols = [("dataset", "{}"), ("mode", "{}"), ("outliers", "{}"), ("policy", "{}"), ("seed", "{}"),
            ("poses", "{}"), ("loop_closures", "{}"), ("rmse_m", "{:.3f}"), ("precision", "{:.4f}"),
            ("recall", "{:.4f}"), ("accepted", "{}"), ("rejected", "{}"), ("time_s", "{:.1f}")]
    rows = [[fmt.format(r[c]) if not (isinstance(r[c], float) and math.isnan(r[c])) else "nan" for c, fmt in cols]
            for r in results]
    widths = [max(len(c), *(len(row[i]) for row in rows)) for i, (c, _) in enumerate(cols)]
    print("  ".join(c.ljust(w) for (c, _), w in zip(cols, widths)))
    for row in rows:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)))


def trial_input(args: argparse.Namespace):
    """The stream to score: a bag (`--bag`), or a dataset with injected outliers."""
    from ..evaluation.sources import bag_input, dataset_input, load_dataset, with_outliers

    if args.bag:
        if args.outliers or args.ground_truth:
            raise SystemExit("evaluate: --bag already holds its outliers and ground truth; drop --outliers/--ground-truth")
        from ..datasets.bag_source import BagFormatError

        try:
            return bag_input(args.bag, args.dim)
        except (BagFormatError, OSError) as err:
            raise SystemExit(f"evaluate: {err}")
    from ..datasets.catalogue import DatasetNotFound

    try:
        dataset = load_dataset(args.dataset, args.data, args.ground_truth)
    except DatasetNotFound as err:
        raise SystemExit(f"evaluate: {err}")
    dataset = with_outliers(dataset, args.outliers, args.policy, args.group_size, args.perfect, args.seed)
    return dataset_input(dataset, args.outliers, args.policy, args.seed, args.group_size)


#: The BackendSettings both `evaluate` and `evaluate sweep` take on the command line.
SETTINGS_ARGUMENTS = ("update_every", "relinearize_threshold", "relinearize_skip", "extra_iterations",
                      "final_relinearizations", "final_tolerance", "final_error_tolerance", "final_restart")


def add_settings_arguments(p: argparse.ArgumentParser) -> None:
    """--update-every ... --final-tolerance, defaults from BackendSettings (docs/isam2.md)."""
    helps = {"update_every": "keyframes per iSAM2 update",
             "final_relinearizations": "at most this many full relinearisations at the end (0 = off)",
             "final_tolerance": "m; the final relinearisations stop when no keyframe moved more than this",
             "final_error_tolerance": "... or when the objective changed by less than this share in a pass",
             "final_restart": "also solve the final graph from the odometry guess, keep the lower objective"}
    for name in SETTINGS_ARGUMENTS:
        default = getattr(BackendSettings, name)
        flag = "--" + name.replace("_", "-")
        if isinstance(default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=helps.get(name))
        else:
            p.add_argument(flag, type=type(default), default=default, help=helps.get(name))


def settings_from(args: argparse.Namespace) -> Dict[str, Any]:
    """The settings given by add_settings_arguments' options."""
    return {name: getattr(args, name) for name in SETTINGS_ARGUMENTS}


def run(args: argparse.Namespace) -> List[Dict[str, Any]]:
    from ..evaluation.run import refusals, run_stream

    modes = args.mode or ["gauss"]
    for m in modes:
        if m not in MODES:
            raise SystemExit(f"evaluate: unknown mode {m!r}; known: {', '.join(sorted(MODES))}")
    trial = trial_input(args)
    params = parse_params(args.param)
    settings = BackendSettings(dim=args.dim or trial.dim, **settings_from(args))
    results = []
    for mode in modes:
        label = {"dataset": trial.name, **trial.label}
        out = run_stream(trial.stream, mode, settings, params, trial.ground_truth, align=trial.align, label=label,
                         progress=_progress(f"{trial.name}/{mode}", args.quiet))
        results.append(out.result.to_dict())
        refused = refusals(out, trial.stream)
        if refused and not args.quiet:
            print(f"evaluate: {trial.name}/{mode}: {refused}", file=sys.stderr)
    return results


def records(argv: List[str]) -> List[Dict[str, Any]]:
    """The `evaluate --json` records of one evaluate command line (one per mode), nothing printed:
    for benchmark scripts."""
    return run(build_parser().parse_args(list(argv) + ["--quiet"]))


def main(argv: Optional[List[str]] = None) -> int:
    from . import sweep_cli

    argv = list(sys.argv[1:] if argv is None else argv)
    if sweep_cli.wants_sweep(argv):  # --protocol ..., report ..., compare ...
        return sweep_cli.main(argv)
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    results = run(args)
    print_table(results)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results[0] if len(results) == 1 else results, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
