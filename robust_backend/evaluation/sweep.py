"""Sweeps: many trials (datasets x modes x policies x outlier counts x seeds), parallel and resumable.

A trial is named by a :class:`TrialKey`; its record (one JSONL line) is ``TrialResult.to_dict()``
plus the key. Records are appended, flushed and fsynced as each trial ends, so a killed sweep
resumes by skipping the keys already in the file (a half-written last line is dropped). When
the sweep ends, :func:`finalize` rewrites the file sorted by key, so its content does not depend
on the order the workers finished in or on where a sweep was interrupted. Trials are
deterministic (seeded outliers, a fixed iSAM2 grouping, one thread per trial), so a resumed file
equals an uninterrupted one field for field except the wall-clock fields :data:`TIMING_FIELDS`,
which stay in the record (Table III reports time) and are left out of :func:`comparable` /
:func:`diff_results` (``evaluate compare A.jsonl B.jsonl``).

Protocols (:data:`PROTOCOLS`):

* ``paper``: Sünderhauf & Protzel's (Sec. III). Manhattan and City10000 with 0, 50, 100, 250,
  500, 1000 injected outliers x the 4 policies (groups of 10, perfect identity measurements as
  Vertigo's ``generateDataset.py -p``) x seeds 1-30; Ring, RingCity, Bovisa-04, Bovisa-06 and the
  41 Bicocca variants as they are. RRR uses Table II's per-dataset rates (odometry rate 0 on
  Manhattan, Ring, RingCity) and, as in the paper, one seed per pairing on City10000.
* ``quick``: a subset for a 2-core machine in under an hour, all modes (see :data:`QUICK`).
* ``consensus``: issue 22's matrix for one mode everywhere (see :data:`CONSENSUS`).

The 0-outlier trial does not depend on policy or seed, so it runs once per (dataset, mode);
the report counts it once per (policy, seed) pairing, as the paper's 720 trials do.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

TIMING_FIELDS: Tuple[str, ...] = ("time_s", "max_update_s")
OUTLIER_POLICIES: Tuple[str, ...] = ("random", "local", "group", "localgroup")
GROUP_SIZE = 10
BICOCCA = tuple(f"bicocca/{i * 0.025:.3f}" for i in range(41))

Items = Tuple[Tuple[str, Any], ...]


def _items(mapping: Optional[Mapping[str, Any]]) -> Items:
    return tuple(sorted((mapping or {}).items()))


# ------------------------------------------------------------------------------------ keys


@dataclass(frozen=True)
class TrialKey:
    """What makes a trial: equal keys give equal results. Build with :func:`make_key`."""

    dataset: str
    mode: str
    policy: str = ""
    outliers: int = 0
    seed: int = 0
    group_size: int = 0
    perfect: bool = False
    params: Items = ()  # mode parameters (``rrr.odometry_rate`` ...)
    settings: Items = ()  # BackendSettings fields that differ from the defaults

    def as_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["params"], d["settings"] = dict(self.params), dict(self.settings)
        return d

    @property
    def id(self) -> str:
        """Canonical JSON of the key: the string a results file is deduplicated on."""
        return json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"))

    @property
    def digest(self) -> str:
        return hashlib.sha1(self.id.encode()).hexdigest()[:16]

    @property
    def group(self) -> Tuple[str, str, str, int, Items, Items]:
        """The key less its seed: trials that differ only by seed."""
        return (self.dataset, self.mode, self.policy, self.outliers, self.params, self.settings)


def make_key(dataset: str, mode: str, policy: str = "", outliers: int = 0, seed: int = 0,
             group_size: int = GROUP_SIZE, perfect: bool = True, params: Optional[Mapping[str, Any]] = None,
             settings: Optional[Mapping[str, Any]] = None) -> TrialKey:
    """A normalised key: without outliers, policy, seed, group size and ``perfect`` do not matter."""
    from ..datasets.outliers import normalize_policy

    if outliers <= 0:
        policy, seed, group_size, perfect, outliers = "", 0, 0, False, 0
    else:
        policy = normalize_policy(policy)
        if "group" not in policy:
            group_size = 0
    return TrialKey(dataset, mode, policy, int(outliers), int(seed), int(group_size), bool(perfect),
                    _items(params), _items(settings))


def key_of(record: Mapping[str, Any]) -> str:
    return record["key"]


# ------------------------------------------------------------------------------- protocols


@dataclass(frozen=True)
class Part:
    """Datasets that share outlier axes (``outliers == (0,)``: run as they are)."""

    datasets: Tuple[str, ...]
    outliers: Tuple[int, ...] = (0,)
    policies: Tuple[str, ...] = OUTLIER_POLICIES
    seeds: Tuple[int, ...] = (0,)
    #: (mode, largest outlier count) pairs: a mode too slow for the larger counts stops there
    #: (lifted by an explicit ``--outliers-counts``)
    caps: Tuple[Tuple[str, int], ...] = ()

    @property
    def injects(self) -> bool:
        return any(n > 0 for n in self.outliers)


@dataclass(frozen=True)
class Protocol:
    name: str
    parts: Tuple[Part, ...]
    note: str = ""


#: Table II: RRR's odometry rate is 0 on the synthetic Manhattan, Ring and RingCity (5 elsewhere,
#: which is the mode's default); our synthetic stand-ins for them likewise.
PAPER_PARAMS: Dict[Tuple[str, str], Dict[str, Any]] = {
    (d, "rrr"): {"rrr.odometry_rate": 0.0} for d in ("manhattan", "ring", "ringcity", "synthetic_grid", "synthetic_ring")}
#: Sec. IV-D: RRR on City10000 was run once per (policy, outliers) pairing.
PAPER_SINGLE_SEED: Tuple[Tuple[str, str], ...] = (("city10000", "rrr"),)

PAPER = Protocol("paper", (
    Part(("manhattan", "city10000"), (0, 50, 100, 250, 500, 1000), OUTLIER_POLICIES, tuple(range(1, 31))),
    Part(("ring", "ringcity", "bovisa04", "bovisa06") + BICOCCA),
), "Sünderhauf & Protzel, Sec. III: 720 trials per synthetic set and mode, real sets as they are")

#: Measured on the 2-core development machine (see benchmarks/results/README.md for the log).
#: About 60 CPU-minutes over all five modes (25-30 min of wall time on 2 idle cores; the log of
#: measured trial times is in benchmarks/results/README.md): Manhattan with 100 and 1000
#: outliers of each policy (seed 1; RRR only with 100: one of its Manhattan trials with 1000
#: takes over 10 min here), Ring, RingCity, Bovisa-04, Bovisa-06 and 3 of the 41 Bicocca
#: variants (the fewest, the middle and the most loop closures). No City10000 (its 10000 poses
#: make a trial several minutes).
QUICK = Protocol("quick", (
    Part(("manhattan",), (100, 1000), OUTLIER_POLICIES, (1,), caps=(("rrr", 100),)),
    Part(("ring", "ringcity", "bovisa04", "bovisa06", "bicocca/0.000", "bicocca/0.500", "bicocca/1.000")),
), "Manhattan x 4 policies x {100, 1000 (not RRR)} x seed 1; Ring, RingCity, Bovisa-04/06, "
   "3 Bicocca variants; no City10000")

#: Issue 22's check of one mode everywhere (``--modes consensus gauss``): the five synthetic sets x
#: {0, 100, 1000} outliers x the 4 policies x seeds 1-3 (the report's table of mean RMSE against
#: the outlier-free optimum), the real sets as they are.
CONSENSUS = Protocol("consensus", (
    Part(("manhattan", "city10000", "ring", "ringcity", "sphere2500"), (0, 100, 1000), OUTLIER_POLICIES, (1, 2, 3)),
    Part(("bovisa04", "bovisa06") + BICOCCA),
), "five synthetic sets x {0, 100, 1000} x 4 policies x seeds 1-3; Bovisa-04/06, 41 Bicocca variants")

PROTOCOLS: Dict[str, Protocol] = {p.name: p for p in (PAPER, QUICK, CONSENSUS)}

#: What a protocol runs instead of a benchmark set whose files are absent (a fresh machine):
#: the project's own worlds with the same outlier axes; other absent sets are left out.
SYNTHETIC_STAND_INS: Dict[str, str] = {"manhattan": "synthetic_grid", "city10000": "synthetic_grid",
                                       "ring": "synthetic_ring", "ringcity": "synthetic_ring"}


def present(dataset: str, data_dir: Optional[str] = None) -> bool:
    """Whether ``dataset`` can be loaded here (synthetic worlds always can)."""
    from ..datasets import synthetic
    from ..datasets.catalogue import is_present

    return dataset in synthetic.SYNTHETIC_NAMES or os.path.isfile(dataset) or is_present(dataset, data_dir)


def with_stand_ins(protocol: Protocol, data_dir: Optional[str] = None,
                   warn: Optional[Callable[[str], None]] = None) -> Protocol:
    """``protocol`` with absent benchmark sets replaced by :data:`SYNTHETIC_STAND_INS` (or dropped)."""
    parts = []
    for part in protocol.parts:
        names: List[str] = []
        for d in part.datasets:
            if present(d, data_dir):
                names.append(d)
                continue
            alt = SYNTHETIC_STAND_INS.get(d)
            if warn:
                warn(f"sweep: dataset {d!r} not found; " + (f"running {alt!r} instead" if alt else "left out"))
            if alt and alt not in names:
                names.append(alt)
        if names:
            parts.append(dataclasses.replace(part, datasets=tuple(names)))
    return dataclasses.replace(protocol, parts=tuple(parts))


@dataclass(frozen=True)
class TrialSpec:
    """A key plus what a worker needs to run it (none of which changes the result)."""

    key: TrialKey
    data_dir: Optional[str] = None
    keep_poses: bool = False


def _select_datasets(protocol: Protocol, datasets: Optional[Sequence[str]]) -> List[Part]:
    """The protocol's parts cut down to ``datasets``; a name in no part makes a part of its own
    (``bicocca`` stands for the 41 variants)."""
    if datasets is None:
        return list(protocol.parts)
    wanted: List[str] = []
    for d in datasets:
        wanted.extend(BICOCCA if d.lower() == "bicocca" else (d,))
    parts = []
    for part in protocol.parts:
        kept = tuple(d for d in part.datasets if d in wanted)
        if kept:
            parts.append(dataclasses.replace(part, datasets=kept))
    covered = {d for p in parts for d in p.datasets}
    extra = tuple(dict.fromkeys(d for d in wanted if d not in covered))
    if extra:
        parts.append(Part(extra, outliers=(0,), seeds=(1,)))
    return parts


def expand(protocol: Protocol, modes: Optional[Sequence[str]] = None, datasets: Optional[Sequence[str]] = None,
           policies: Optional[Sequence[str]] = None, outliers: Optional[Sequence[int]] = None,
           seeds: Optional[Sequence[int]] = None, params: Optional[Mapping[str, Any]] = None,
           settings: Optional[Mapping[str, Any]] = None, group_size: int = GROUP_SIZE, perfect: bool = True,
           data_dir: Optional[str] = None, keep_poses: bool = True, stand_ins: bool = True,
           warn: Optional[Callable[[str], None]] = None) -> List[TrialSpec]:
    """Every trial of ``protocol`` after the selection flags, each key once, in a stable order.

    ``stand_ins``: benchmark sets absent from the data directory are replaced by the synthetic
    worlds of :data:`SYNTHETIC_STAND_INS` (or left out), with a message to ``warn``. Only the
    protocol's own list is: with ``datasets`` given, the trials are the same whatever the data
    directory holds (a stand-in put into a part of real sets would otherwise lose the outlier
    axes that an explicitly named synthetic world gets as "a name outside the protocol").

    ``policies`` / ``outliers`` / ``seeds`` replace the axes of the parts that inject outliers and
    of datasets added by ``datasets``; real sets in a protocol stay as they are. ``params``
    override the protocol's per-dataset mode parameters. ``keep_poses`` marks the first seed of
    each (dataset, mode, policy, outliers) for a trajectory plot.
    """
    from ..robust import MODES

    modes = list(modes or MODES)
    for m in modes:
        if m not in MODES:
            raise ValueError(f"unknown mode {m!r}; known: {', '.join(MODES)}")
    if stand_ins and datasets is None:
        protocol = with_stand_ins(protocol, data_dir, warn)
    covered = {d for p in protocol.parts for d in p.datasets}
    out: Dict[str, TrialSpec] = {}
    first_seed: Dict[Tuple, int] = {}
    for part in _select_datasets(protocol, datasets):
        own = part.injects or any(d not in covered for d in part.datasets)
        pol = tuple(policies) if (own and policies) else part.policies
        cnt = tuple(outliers) if (own and outliers is not None) else part.outliers
        sds = tuple(seeds) if (own and seeds) else part.seeds
        for dataset in part.datasets:
            for mode in modes:
                p = {**PAPER_PARAMS.get((dataset, mode), {}), **(params or {})}
                _check_params(mode, p)
                mode_seeds = sds[:1] if (dataset, mode) in PAPER_SINGLE_SEED and protocol.name == "paper" else sds
                cap = dict(part.caps).get(mode) if not (own and outliers is not None) else None
                for n in cnt:
                    if cap is not None and n > cap:
                        continue
                    for policy in (pol if n > 0 else ("",)):
                        for seed in mode_seeds:
                            key = make_key(dataset, mode, policy, n, seed, group_size, perfect, p, settings)
                            if key.id in out:
                                continue
                            keep = keep_poses and key.group not in first_seed
                            first_seed.setdefault(key.group, key.seed)
                            out[key.id] = TrialSpec(key, data_dir, keep)
    return list(out.values())


@lru_cache(maxsize=None)
def _checked(mode: str, params: Items) -> None:
    from ..robust import make_mode

    make_mode(mode, 2, dict(params))  # ValueError on an unknown or invalid parameter


def _check_params(mode: str, params: Mapping[str, Any]) -> None:
    """Refuse a bad ``--param`` before the sweep starts, not as a failed record per trial."""
    _checked(mode, _items(params))


#: Rough seconds of a gauss trial without outliers, and how much a mode and outliers add (from
#: the measurements in benchmarks/results/README.md). Only the order trials start in uses it:
#: the longest first, so that no long trial starts last and leaves a worker idle.
_BASE_SECONDS = {"manhattan": 8.0, "city10000": 60.0, "ring": 0.2, "ringcity": 3.0, "bovisa04": 50.0,
                 "bovisa06": 50.0, "synthetic_grid": 3.0, "synthetic_ring": 0.5}
_MODE_FACTOR = {"gauss": 1.0, "sc": 2.0, "mm": 0.8, "dcs": 1.0, "rrr": 1.0}
_SLOW = {("manhattan", "rrr"): 12.0, ("city10000", "rrr"): 12.0, ("ringcity", "rrr"): 20.0}


def estimated_seconds(key: TrialKey) -> float:
    base = _BASE_SECONDS.get(key.dataset, 8.0 if key.dataset.startswith("bicocca/") else 10.0)
    factor = _SLOW.get((key.dataset, key.mode), _MODE_FACTOR.get(key.mode, 2.0))
    return base * factor * (1.0 + key.outliers / 250.0)


def longest_first(specs: Sequence[TrialSpec]) -> List[TrialSpec]:
    """The order trials start in: round by round, one trial of every (dataset, mode) cell per
    round, the longest first within a round. So an interrupted sweep has every cell of the
    tables that it can (a round costs about one trial per cell), and no long trial of a round
    starts last."""
    cost = {id(s): estimated_seconds(s.key) for s in specs}
    rounds: Dict[int, int] = {}
    seen: Dict[Tuple[str, str, Items], int] = {}
    for s in sorted(specs, key=lambda s: -cost[id(s)]):
        cell = (s.key.dataset, s.key.mode, s.key.params)
        rounds[id(s)] = seen.get(cell, 0)
        seen[cell] = rounds[id(s)] + 1
    return sorted(specs, key=lambda s: (rounds[id(s)], -cost[id(s)]))  # stable: ties keep their order


# ---------------------------------------------------------------------------------- a trial


@lru_cache(maxsize=4)
def _base_dataset(name: str, data_dir: Optional[str]):
    from .sources import load_dataset

    return load_dataset(name, data_dir)


def settings_for(key: TrialKey, dim: int):
    from ..core.graph import BackendSettings

    return BackendSettings(**{"dim": dim, **dict(key.settings)})


def run_trial(spec: TrialSpec) -> Dict[str, Any]:
    """Run one trial; the record, plus ``"_poses"`` (xy arrays) when ``spec.keep_poses``.

    Top level and argument-only, so that process pools and Dask workers can call it."""
    from .run import run_stream
    from .sources import dataset_input, with_outliers

    k = spec.key
    dataset = with_outliers(_base_dataset(k.dataset, spec.data_dir), k.outliers, k.policy or "random",
                            k.group_size or GROUP_SIZE, k.perfect, k.seed)
    trial = dataset_input(dataset, k.outliers, k.policy or "random", k.seed, k.group_size)
    settings = settings_for(k, trial.dim)
    label = {"dataset": k.dataset, **trial.label}
    try:
        out = run_stream(trial.stream, k.mode, settings, dict(k.params), trial.ground_truth, align=trial.align,
                         label=label)
    except Exception as err:  # the trial's own outcome (e.g. an indeterminate system): recorded, not retried
        return failed_record(k, trial, err)
    record = out.result.to_dict()
    record.update(dataset=k.dataset, policy=k.policy, seed=k.seed, group_size=k.group_size, perfect=k.perfect,
                  settings=dict(k.settings), key=k.id)
    if k.outliers > 0 and dataset.ground_truth:  # for Table IV's recall ceiling (consistency.py)
        from .consistency import consistent_outliers

        record["consistent_outliers"] = consistent_outliers(dataset)
    if spec.keep_poses:
        record["_poses"] = trajectory_arrays(out.poses, trial.ground_truth, trial.align)
    return record


def failed_record(key: TrialKey, trial, err: BaseException) -> Dict[str, Any]:
    """The record of a trial that raised: RMSE and scores NaN, ``error`` = the exception's first line.

    Such a trial is deterministic like any other, so it is written and not run again on resume
    (a worker that dies, by contrast, writes nothing and the trial runs again)."""
    from .run import TrialResult

    nan = float("nan")
    result = TrialResult(dataset=key.dataset, mode=key.mode, outliers=key.outliers, policy=key.policy,
                         seed=key.seed, poses=0, loop_closures=0, rmse_m=nan, precision=nan, recall=nan,
                         accepted=0, rejected=0, time_s=0.0, dim=trial.dim, group_size=key.group_size,
                         params=dict(key.params))
    record = result.to_dict()
    text = (str(err).strip().splitlines() or [""])[0]
    record.update(perfect=key.perfect, settings=dict(key.settings), key=key.id,
                  error=f"{type(err).__name__}: {text}"[:300])
    return record


def trajectory_arrays(poses, ground_truth, align: bool) -> Dict[str, np.ndarray]:
    """Estimate xy (aligned onto the ground truth for real sets, as the paper plots them) and
    the ground truth xy over the same keyframes, as float32."""
    from ..core.edges import pose_xy
    from .metrics import aligned_positions

    if ground_truth and align:
        ids, est, gt = aligned_positions(poses, ground_truth)
        est, gt = est[:, :2], gt[:, :2]
    else:
        ids = sorted(poses)
        est = np.array([pose_xy(poses[i]) for i in ids]) if ids else np.zeros((0, 2))
        gt_ids = [i for i in ids if ground_truth and i in ground_truth]
        gt = np.array([pose_xy(ground_truth[i]) for i in gt_ids]) if gt_ids else np.zeros((0, 2))
    return {"ids": np.asarray(ids, dtype=np.int32), "xy": np.asarray(est, dtype=np.float32),
            "gt": np.asarray(gt, dtype=np.float32)}


# --------------------------------------------------------------------------- results file


def read_results(path: os.PathLike | str) -> List[Dict[str, Any]]:
    """Every complete record (the last one per key); a torn last line is skipped."""
    p = Path(path)
    if not p.is_file():
        return []
    records: Dict[str, Dict[str, Any]] = {}
    lines = p.read_bytes().split(b"\n")
    for n, raw in enumerate(lines):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except ValueError:
            if n < len(lines) - 1:
                sys.stderr.write(f"sweep: {p}:{n + 1}: unreadable line skipped\n")
            continue
        if isinstance(rec, dict) and "key" in rec:
            records[rec["key"]] = rec
    return list(records.values())


def repair(path: os.PathLike | str) -> None:
    """Cut a torn last line (a kill mid-write) so that the next record starts on its own line."""
    p = Path(path)
    if not p.is_file():
        return
    data = p.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(p, "r+b") as fh:
            fh.truncate(data.rfind(b"\n") + 1)
            fh.flush()
            os.fsync(fh.fileno())


class ResultsFile:
    """Append-only JSONL; every record is on disk (fsync) before the next trial is counted."""

    def __init__(self, path: os.PathLike | str, poses_dir: Optional[os.PathLike | str] = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        repair(self.path)
        self.done = {key_of(r) for r in read_results(self.path)}
        self.poses_dir = Path(poses_dir) if poses_dir else None
        self._fh = open(self.path, "a", encoding="utf-8")

    def append(self, record: Dict[str, Any]) -> None:
        poses = record.pop("_poses", None)
        if poses is not None and self.poses_dir is not None:
            save_poses(self.poses_dir, record, poses)  # before the line: a listed trial has its poses
        self._fh.write(canonical_line(record) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.done.add(record["key"])

    def close(self) -> None:
        self._fh.close()


def poses_dir_for(results: os.PathLike | str) -> Path:
    """``quick.jsonl`` -> ``quick.poses/`` beside it."""
    p = Path(results)
    return p.with_name(p.stem + ".poses")


def save_poses(directory: Path, record: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    name = hashlib.sha1(record["key"].encode()).hexdigest()[:16]
    path = directory / f"{name}.npz"
    tmp = directory / f".{name}.tmp.npz"
    np.savez_compressed(tmp, key=np.array(record["key"]), **arrays)
    os.replace(tmp, path)
    return path


def load_poses(directory: os.PathLike | str) -> Dict[str, Dict[str, np.ndarray]]:
    """key id -> {"ids", "xy", "gt"} for every saved trajectory."""
    out: Dict[str, Dict[str, np.ndarray]] = {}
    d = Path(directory)
    if not d.is_dir():
        return out
    for f in sorted(d.glob("*.npz")):
        if f.name.startswith("."):
            continue
        with np.load(f) as z:
            out[str(z["key"])] = {k: z[k] for k in z.files if k != "key"}
    return out


def comparable(record: Mapping[str, Any]) -> str:
    """A record less its timing fields, as canonical JSON (NaN compares equal to itself)."""
    return json.dumps({k: v for k, v in record.items() if k not in TIMING_FIELDS}, sort_keys=True)


def canonical_line(record: Mapping[str, Any]) -> str:
    return json.dumps(record, sort_keys=True)


def finalize(path: os.PathLike | str) -> int:
    """Rewrite ``path`` in its deterministic form: one line per key (the last record of a key
    wins), sorted by key, keys of each record sorted. Trials finish in whatever order the
    workers make, and a resumed sweep appends in yet another order; after this the file
    depends only on the set of trials (and, in :data:`TIMING_FIELDS`, on the wall clock).
    Atomic (temporary file + rename), so a kill during it leaves the old or the new file."""
    p = Path(path)
    records = sorted(read_results(p), key=key_of)
    tmp = p.with_name(f".{p.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        for r in records:
            fh.write(canonical_line(r) + "\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, p)
    return len(records)


def diff_results(a: os.PathLike | str, b: os.PathLike | str) -> List[str]:
    """Differences between two results files, timing fields aside (empty: the same results)."""
    ra = {key_of(r): r for r in read_results(a)}
    rb = {key_of(r): r for r in read_results(b)}
    out = [f"only in {a}: {k}" for k in sorted(set(ra) - set(rb))]
    out += [f"only in {b}: {k}" for k in sorted(set(rb) - set(ra))]
    for k in sorted(set(ra) & set(rb)):
        if comparable(ra[k]) != comparable(rb[k]):
            fields = sorted(f for f in set(ra[k]) | set(rb[k]) if f not in TIMING_FIELDS
                            and json.dumps(ra[k].get(f), sort_keys=True) != json.dumps(rb[k].get(f), sort_keys=True))
            out.append(f"differs: {k}: {', '.join(fields)}")
    return out


# ------------------------------------------------------------------------------- progress


class Progress:
    """Trials done / total and the time left, on stderr (a line per trial off a terminal).

    The time left is the elapsed time scaled by the estimated cost (:func:`estimated_seconds`)
    still to run over the cost run so far, when ``cost`` is given: trials start longest first,
    so a per-trial average would overstate it."""

    def __init__(self, total: int, done: int, quiet: bool = False, stream=None, cost: float = 0.0) -> None:
        self.total, self.done, self.start_done = total, done, done
        self.quiet, self.stream = quiet, stream or sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.monotonic()
        self.failed = 0
        self.cost_left, self.cost_done = cost, 0.0
        self._show("")

    def step(self, label: str, ok: bool = True, cost: float = 0.0) -> None:
        self.done += ok
        self.failed += not ok
        self.cost_done += cost
        self.cost_left = max(0.0, self.cost_left - cost)
        self._show(label)

    def eta(self) -> Optional[float]:
        ran = self.done + self.failed - self.start_done
        left = self.total - self.done - self.failed
        if ran <= 0:
            return None
        elapsed = time.monotonic() - self.t0
        if self.cost_done > 0:
            return elapsed * self.cost_left / self.cost_done if left else 0.0
        return elapsed / ran * left

    def _show(self, label: str) -> None:
        if self.quiet:
            return
        pct = 100.0 * self.done / max(self.total, 1)
        bar = "#" * int(pct // 4)
        eta = self.eta()
        left = "?" if eta is None else _hms(eta)
        fail = f", {self.failed} failed" if self.failed else ""
        text = (f"sweep [{bar:<25}] {self.done}/{self.total} trials{fail} ({pct:5.1f}%), "
                f"elapsed {_hms(time.monotonic() - self.t0)}, left ~{left}  {label}")
        if self.tty:
            self.stream.write("\r" + text[:160].ljust(160))
            if self.done + self.failed >= self.total:
                self.stream.write("\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _label(key: TrialKey) -> str:
    extra = f" {key.policy} {key.outliers} #{key.seed}" if key.outliers else ""
    return f"{key.dataset}/{key.mode}{extra}"


# ---------------------------------------------------------------------------------- runners

Done = Callable[[TrialSpec, Optional[Dict[str, Any]], Optional[BaseException]], None]


def _exit_with_parent(parent: int) -> None:
    """Pool worker initializer: leave when the sweep process is gone (killed with SIGKILL, the
    pool cannot tell its workers, which would run their trial to the end and then wait forever)."""
    import threading

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _run_pool(specs: Sequence[TrialSpec], workers: int, done: Done) -> None:
    """A local process pool (spawned workers: gtsam does not like fork)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx, initializer=_exit_with_parent,
                                initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(run_trial, s): s for s in specs}
        try:
            for fut in cf.as_completed(futures):
                err = fut.exception()
                done(futures[fut], None if err else fut.result(), err)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _run_dask(specs: Sequence[TrialSpec], address: str, done: Done) -> None:
    """A Dask distributed cluster at ``address`` (workers need this package installed)."""
    from distributed import Client, as_completed

    with Client(address, timeout="30s") as client:
        futures = [client.submit(run_trial, s, key=f"trial-{s.key.digest}", pure=False, priority=len(specs) - n)
                   for n, s in enumerate(specs)]  # in the order given (longest first)
        by_key = {f.key: s for f, s in zip(futures, specs)}
        try:
            for fut in as_completed(futures):
                spec = by_key[fut.key]
                if fut.status == "error":
                    done(spec, None, fut.exception())
                else:
                    done(spec, fut.result(), None)
                fut.release()
        except BaseException:
            client.cancel(futures)
            raise


@dataclass
class SweepSummary:
    total: int
    skipped: int
    ran: int
    failed: List[Tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0


def run_sweep(specs: Sequence[TrialSpec], results: os.PathLike | str, workers: int = 2,
              scheduler: Optional[str] = None, save_poses: bool = True, quiet: bool = False) -> SweepSummary:
    """Run the trials not yet in ``results``, appending each record as it finishes."""
    t0 = time.monotonic()
    out = ResultsFile(results, poses_dir_for(results) if save_poses else None)
    todo = longest_first([s for s in specs if s.key.id not in out.done])
    summary = SweepSummary(len(specs), len(specs) - len(todo), 0)
    progress = Progress(len(specs), summary.skipped, quiet, cost=sum(estimated_seconds(s.key) for s in todo))

    def done(spec: TrialSpec, record: Optional[Dict[str, Any]], err: Optional[BaseException]) -> None:
        if err is not None or record is None:
            summary.failed.append((spec.key.id, repr(err)))
            sys.stderr.write(f"\nsweep: trial {_label(spec.key)} failed: {err!r}\n")
            progress.step(_label(spec.key), ok=False, cost=estimated_seconds(spec.key))
            return
        out.append(record)
        summary.ran += 1
        progress.step(_label(spec.key), cost=estimated_seconds(spec.key))

    try:
        if todo:
            if scheduler:
                _run_dask(todo, scheduler, done)
            else:
                _run_pool(todo, workers, done)
    finally:
        out.close()
    finalize(results)
    summary.seconds = time.monotonic() - t0
    return summary
