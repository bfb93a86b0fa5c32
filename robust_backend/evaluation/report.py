"""Tables and plots from a sweep's JSONL, shaped like the paper's Table III / IV and Figs. 2-4, 6.

``report(results, out_dir)`` writes ``table_iii.md`` (with the real sets' mean aligned error
beside their RMSE), ``table_iv.md``, ``report.md`` (both tables,
the median-RMSE breakdown and the plots) and PNGs. The paper's numbers
(:mod:`.paper_numbers`) stand in columns beside ours.

Statistics follow the paper: Table III is over all trials of a dataset (the 0-outlier trial,
which runs once, counts once per (policy, seed) pairing of the same dataset and mode, as the
paper's 720 trials include it 120 times); the best mode is the one with the lowest mean RMSE.
Table IV is over the trials with injected outliers only (precision is undefined without them).
"""
from __future__ import annotations

import math
import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from . import paper_numbers as paper
from .consistency import recall_ceiling
from .sweep import OUTLIER_POLICIES, PAPER_PARAMS, load_poses, poses_dir_for, read_results

MODE_COLORS = {"sc": "tab:red", "mm": "tab:blue", "rrr": "tab:green", "gauss": "0.25", "dcs": "tab:orange"}
MODE_ORDER = ("gauss", "sc", "mm", "dcs", "rrr")


def mode_label(record: Mapping[str, Any]) -> str:
    """The mode, plus any parameters beyond the protocol's own (so parameter sweeps stay apart)."""
    mode = record["mode"]
    own = PAPER_PARAMS.get((record["dataset"], mode), {})
    extra = {k: v for k, v in (record.get("params") or {}).items() if own.get(k, object()) != v}
    if not extra:
        return mode
    return f"{mode} ({', '.join(f'{k}={v}' for k, v in sorted(extra.items()))})"


def _mode_sort(label: str) -> Tuple[int, str]:
    base = label.split(" ", 1)[0]
    return (MODE_ORDER.index(base) if base in MODE_ORDER else len(MODE_ORDER), label)


def _policy_sort(policy: str) -> Tuple[int, str]:
    """The paper's order: random, local, group, local group."""
    return (OUTLIER_POLICIES.index(policy) if policy in OUTLIER_POLICIES else len(OUTLIER_POLICIES), policy)


def _group_sort(group: str) -> Tuple[int, str]:
    return (paper.ROW_ORDER.index(group) if group in paper.ROW_ORDER else len(paper.ROW_ORDER), group)


def weights(records: Sequence[Mapping[str, Any]]) -> List[int]:
    """How many trials each record stands for: a 0-outlier record counts once per distinct
    (policy, seed) pairing run with outliers on the same dataset and mode, else once."""
    pairings: Dict[Tuple, set] = defaultdict(set)
    for r in records:
        if r["outliers"] > 0:
            pairings[(r["dataset"], mode_label(r))].add((r["policy"], r["seed"]))
    return [max(1, len(pairings.get((r["dataset"], mode_label(r)), ()))) if r["outliers"] == 0 else 1
            for r in records]


@dataclass
class Cell:
    """Statistics of one (dataset row, mode)."""

    trials: int
    median: float
    mean: float
    max: float
    time: float
    precision: float = math.nan
    recall: float = math.nan
    pr_trials: int = 0
    ceiling: float = math.nan  # mean best reachable recall (see consistency.py)
    failed: int = 0  # trials that raised (``error`` in the record); in ``trials``, not in the RMSE
    accepted: float = math.nan  # mean accepted loop closures (of ``closures``), trials as they are
    closures: float = math.nan
    # median / mean / max over trials of each trial's mean aligned xy error (real sets only)
    mean_error: Tuple[float, float, float] = (math.nan, math.nan, math.nan)

    @property
    def trials_text(self) -> str:
        return f"{self.trials} ({self.failed} failed)" if self.failed else str(self.trials)


def _finite(values: Iterable[float]) -> List[float]:
    return [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]


def cells(records: Sequence[Mapping[str, Any]]) -> Dict[str, Dict[str, Cell]]:
    """row -> mode label -> statistics, with the 0-outlier weighting of :func:`weights`."""
    by: Dict[Tuple[str, str], List[Tuple[Mapping[str, Any], int]]] = defaultdict(list)
    for r, w in zip(records, weights(records)):
        by[(paper.group_of(r["dataset"]), mode_label(r))].append((r, w))
    out: Dict[str, Dict[str, Cell]] = defaultdict(dict)
    for (group, mode), rows in by.items():
        rmse = _finite(v for r, w in rows for v in [r["rmse_m"]] * w)
        times = [r["time_s"] for r, w in rows if not r.get("error") for _ in range(w)]
        noisy = [r for r, _ in rows if r["outliers"] > 0 and not r.get("error")]
        c = Cell(sum(w for _, w in rows), *(_stats(rmse)), float(np.mean(times)) if times else math.nan)
        c.failed = sum(w for r, w in rows if r.get("error"))
        c.mean_error = _stats(_finite(v for r, w in rows for v in [r.get("ate_mean_m")] * w))
        if noisy:
            c.precision = 100.0 * float(np.mean([r["precision"] for r in noisy]))
            c.recall = 100.0 * float(np.mean([r["recall"] for r in noisy]))
            c.pr_trials = len(noisy)
            reachable = _finite(recall_ceiling(r) for r in noisy)
            if len(reachable) == len(noisy):
                c.ceiling = 100.0 * float(np.mean(reachable))
        plain = [r for r, _ in rows if r["outliers"] == 0 and not r.get("error")]
        if plain:
            c.accepted = float(np.mean([r["accepted"] for r in plain]))
            c.closures = float(np.mean([r["loop_closures"] for r in plain]))
        out[group][mode] = c
    return out


def _stats(values: Sequence[float]) -> Tuple[float, float, float]:
    if not values:
        return math.nan, math.nan, math.nan
    a = np.asarray(values, dtype=float)
    return float(np.median(a)), float(np.mean(a)), float(np.max(a))


def _f(x: Optional[float], digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if abs(x) < 0.1 and x != 0:
        return f"{x:.3f}"
    return f"{x:.{digits}f}"


def _p(x: Optional[float]) -> str:
    """A published number as the paper prints it (transcribed with its precision)."""
    return "–" if x is None else f"{x:g}"


def _best(row: Mapping[str, Cell]) -> Optional[str]:
    scored = [(c.mean, m) for m, c in row.items() if not math.isnan(c.mean)]
    return min(scored)[1] if scored else None


def table_iii(stats: Mapping[str, Mapping[str, Cell]]) -> str:
    """Table III: RMSE median / mean / max and mean time per dataset and mode, ours then the paper's."""
    lines = [
        "## Table III: RMSE [m] and time [s] (ours | paper, Sünderhauf & Protzel 2013, Table III)",
        "",
        "Best = lowest mean RMSE (**bold**, ★ ours; ☆ the paper's best). Median and max are shown "
        "only for rows of several trials, as in the paper. Time: ours is the incremental back-end's "
        "wall time over the whole stream; the paper's is batch Gauss-Newton (50 iterations) on an i7. "
        "Rows without trials of ours show the paper's numbers alone.",
        "",
        "| dataset | mode | trials | median | mean | max | time | paper median | paper mean | paper max | paper time |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for group in sorted(set(stats) | set(paper.TABLE_III), key=_group_sort):
        row = stats.get(group, {})
        best = _best(row)
        pub = paper.TABLE_III.get(group, {})
        pub_best = paper.TABLE_III_BEST.get(group)
        for mode in sorted(set(row) | set(pub), key=_mode_sort):
            c = row.get(mode)
            p = pub.get(mode)
            several = c is not None and c.trials > 1
            mean = _f(c.mean) if c else "–"
            name = mode
            if mode == best:
                mean, name = f"**{mean}**", f"**{mode}** ★"
            pmean = _p(p[1]) if p else ""
            if p and mode == pub_best:
                pmean = f"**{pmean}** ☆"
            lines.append("| " + " | ".join([
                group, name, c.trials_text if c else "0",
                _f(c.median) if several else "–", mean, _f(c.max) if several else "–",
                _f(c.time) if c else "–",
                _p(p[0]) if p else "", pmean, _p(p[2]) if p else "", _p(p[3]) if p else "",
            ]) + " |")
    lines.append("")
    return "\n".join(lines)


def table_mean_error(stats: Mapping[str, Mapping[str, Cell]]) -> str:
    """Table III again for the rows scored by the mean aligned error (the real sets): the
    statistic the paper's numbers of those rows are (the Rawseeds get_ATE; docs/evaluation.md, Metrics)."""
    rows = [(g, m, c) for g in sorted(stats, key=_group_sort) for m, c in sorted(stats[g].items(),
            key=lambda kv: _mode_sort(kv[0])) if not math.isnan(c.mean_error[1])]
    if not rows:
        return ""
    lines = [
        "## Table III, real sets: mean aligned error [m] (ours | paper)",
        "",
        "Each trial's mean (not RMS) of the xy errors after the alignment to the ground truth "
        "(`metrics.ate_statistics`): the ATE the paper's get_ATE gives for Bovisa and Bicocca, so the "
        "paper's columns compare with these.",
        "",
        "| dataset | mode | trials | median | mean | max | paper median | paper mean | paper max |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for group, mode, c in rows:
        p = paper.TABLE_III.get(group, {}).get(mode)
        median, mean, most = c.mean_error
        several = c.trials > 1
        lines.append("| " + " | ".join([
            group, mode, c.trials_text, _f(median) if several else "–", _f(mean), _f(most) if several else "–",
            _p(p[0]) if p else "", _p(p[1]) if p else "", _p(p[2]) if p else "",
        ]) + " |")
    lines.append("")
    return "\n".join(lines)


def table_iv(stats: Mapping[str, Mapping[str, Cell]]) -> str:
    """Table IV: mean precision / recall [%] over trials with injected outliers."""
    lines = [
        "## Table IV: mean precision / recall [%] (ours | paper, Sünderhauf & Protzel 2013, Table IV)",
        "",
        "Over the trials with injected outliers (recall 100 % = every false loop closure rejected, "
        "precision 100 % = no true one rejected). Continuous weights (SC) are scored at each trial's "
        "max-F threshold, as in the paper. Ceiling: the mean recall of an oracle that rejects exactly "
        "the injected outliers outside the 95 % chi2 bound of the ground truth; the others agree with "
        "the true map and look like true loop closures to any back-end "
        "(`robust_backend/evaluation/consistency.py`, `benchmarks/outlier_consistency.py`).",
        "",
        "| dataset | mode | trials | precision | recall | ceiling | paper precision | paper recall |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for group in sorted(set(stats) | set(paper.TABLE_IV), key=_group_sort):
        row = stats.get(group, {})
        pub = paper.TABLE_IV.get(group, {})
        if not any(c.pr_trials for c in row.values()) and not pub:
            continue
        for mode in sorted(set(row) | set(pub), key=_mode_sort):
            c = row.get(mode)
            p = pub.get(mode)
            lines.append("| " + " | ".join([
                group, mode, str(c.pr_trials) if c else "0",
                _f(c.precision) if c and c.pr_trials else "–", _f(c.recall) if c and c.pr_trials else "–",
                _f(c.ceiling) if c and c.pr_trials else "–",
                _p(p[0]) if p else "", _p(p[1]) if p else "",
            ]) + " |")
    lines.append("")
    return "\n".join(lines)


def table_accepted(stats: Mapping[str, Mapping[str, Cell]]) -> str:
    """Loop closures accepted on the trials without injected outliers (the paper's Sec. IV-E
    counts: MM rejected all 26 of Ring and all 901 of RingCity, RRR 154 of RingCity's)."""
    rows = [(g, m, c) for g in sorted(stats, key=_group_sort) for m, c in sorted(stats[g].items(),
            key=lambda kv: _mode_sort(kv[0])) if not math.isnan(c.accepted)]
    if not rows:
        return ""
    lines = ["## Loop closures accepted, trials without injected outliers (mean over the row's sets)", "",
             "| dataset | mode | accepted | of |", "|---|---|---:|---:|"]
    for g, m, c in rows:
        lines.append(f"| {g} | {m} | {c.accepted:.1f} | {c.closures:.1f} |".replace(".0 |", " |"))
    lines.append("")
    return "\n".join(lines)


def failures(records: Sequence[Mapping[str, Any]]) -> str:
    bad = [r for r in records if r.get("error")]
    if not bad:
        return ""
    lines = ["## Failed trials (no estimate; left out of the RMSE columns)", "",
             "| dataset | mode | policy | outliers | seed | error |", "|---|---|---|---:|---:|---|"]
    for r in sorted(bad, key=lambda r: (r["dataset"], r["mode"], r["policy"], r["outliers"], r["seed"])):
        lines.append(f"| {r['dataset']} | {mode_label(r)} | {r['policy']} | {r['outliers']} | {r['seed']} | "
                     f"{r['error'].replace('|', '/')} |")
    lines.append("")
    return "\n".join(lines)


def medians_by_outliers(records: Sequence[Mapping[str, Any]],
                        statistic: Callable[[List[float]], float] = np.median) -> Dict[str, Dict[str, Dict[str, Dict[int, float]]]]:
    """row -> policy -> mode -> outliers -> median RMSE (0 outliers shared by every policy); another
    ``statistic`` of the seeds' RMSE (np.mean: :func:`table_vs_outlier_free`) on request."""
    vals: Dict[Tuple[str, str, str, int], List[float]] = defaultdict(list)
    noisy_groups = {paper.group_of(r["dataset"]) for r in records if r["outliers"] > 0}
    policies: Dict[str, set] = defaultdict(set)
    for r in records:
        g = paper.group_of(r["dataset"])
        if g in noisy_groups and r["outliers"] > 0:
            policies[g].add(r["policy"])
    for r in records:
        g = paper.group_of(r["dataset"])
        if g not in noisy_groups:
            continue
        for pol in ([r["policy"]] if r["outliers"] > 0 else policies[g]):
            vals[(g, pol, mode_label(r), r["outliers"])].extend(_finite([r["rmse_m"]]))
    out: Dict[str, Dict[str, Dict[str, Dict[int, float]]]] = {}
    for (g, pol, mode, n), v in vals.items():
        if v:
            out.setdefault(g, {}).setdefault(pol, {}).setdefault(mode, {})[n] = float(statistic(v))
    return out


#: A cell of :func:`table_vs_outlier_free` passes within this ratio of the outlier-free optimum.
WITHIN = 1.05


def vs_outlier_free(means: Mapping[str, Mapping[str, Mapping[str, Mapping[int, float]]]]
                    ) -> Dict[str, Dict[str, Dict[str, Dict[int, float]]]]:
    """row -> policy -> mode -> outliers -> mean RMSE over the seeds / the outlier-free optimum
    (gauss with 0 outliers when the results have it, else the mode's own 0-outlier run)."""
    out: Dict[str, Dict[str, Dict[str, Dict[int, float]]]] = {}
    for g, by_policy in means.items():
        for pol, by_mode in by_policy.items():
            for mode, by_n in by_mode.items():
                optimum = by_policy.get("gauss", {}).get(0, by_n.get(0))
                if not optimum:
                    continue
                for n, rmse in by_n.items():
                    if n > 0:
                        out.setdefault(g, {}).setdefault(pol, {}).setdefault(mode, {})[n] = rmse / optimum
    return out


def table_vs_outlier_free(ratios: Mapping[str, Mapping[str, Mapping[str, Mapping[int, float]]]]) -> str:
    """Issue 22's check: mean RMSE over the seeds against the outlier-free optimum, each cell;
    **over** where it is above WITHIN."""
    if not ratios:
        return ""
    cells_in = [r for g in ratios.values() for p in g.values() for m in p.values() for r in m.values()]
    within = sum(r <= WITHIN for r in cells_in)
    lines = [f"## Mean RMSE over the seeds / the outlier-free optimum ({within} of {len(cells_in)} cells "
             f"within {100 * (WITHIN - 1):.0f} %)", ""]
    return "\n".join(lines + _policy_tables(ratios, lambda m, n: "-" if n not in m else (
        f"{m[n]:.3f}" + (" **over**" if m[n] > WITHIN else ""))))


def _policy_tables(nested: Mapping[str, Mapping[str, Mapping[str, Mapping[int, float]]]],
                   cell: Callable[[Mapping[int, float], int], str]) -> List[str]:
    """Markdown lines: per row a table of policy x mode against the outlier counts, ``cell``
    formatting one mode's value at one count."""
    lines: List[str] = []
    for g in sorted(nested, key=_group_sort):
        counts = sorted({n for pol in nested[g].values() for m in pol.values() for n in m})
        lines += [f"### {g}", "", "| policy | mode | " + " | ".join(str(n) for n in counts) + " |",
                  "|---|---|" + "---:|" * len(counts)]
        for pol in sorted(nested[g], key=_policy_sort):
            for mode in sorted(nested[g][pol], key=_mode_sort):
                m = nested[g][pol][mode]
                lines.append(f"| {pol} | {mode} | " + " | ".join(cell(m, n) for n in counts) + " |")
        lines.append("")
    return lines


def table_by_outliers(med: Mapping[str, Mapping[str, Mapping[str, Mapping[int, float]]]]) -> str:
    lines = ["## Median RMSE [m] by policy and number of outliers (the numbers behind Fig. 4, bottom)", ""]
    return "\n".join(lines + _policy_tables(med, lambda m, n: _f(m.get(n))))


# ------------------------------------------------------------------------------------ plots


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-." else "_" for ch in text.lower())


def _color(mode: str, k: int) -> str:
    return MODE_COLORS.get(mode.split(" ", 1)[0], f"C{k % 10}")


def plot_boxplots(records: Sequence[Mapping[str, Any]], out_dir: Path) -> List[Path]:
    """RMSE distribution per mode for rows of several trials (Fig. 3 Bicocca, Fig. 4 top)."""
    plt = _pyplot()
    by: Dict[str, Dict[str, List[float]]] = defaultdict(lambda: defaultdict(list))
    for r, w in zip(records, weights(records)):
        by[paper.group_of(r["dataset"])][mode_label(r)].extend(_finite([r["rmse_m"]]) * w)
    written = []
    for group, modes in sorted(by.items(), key=lambda kv: _group_sort(kv[0])):
        if max((len(v) for v in modes.values()), default=0) < 2:
            continue
        labels = sorted((m for m in modes if modes[m]), key=_mode_sort)
        data = [modes[m] for m in labels]
        fig, ax = plt.subplots(figsize=(1.3 * len(labels) + 2.5, 4.2))
        box = ax.boxplot(data, patch_artist=True, showfliers=True)
        ax.set_xticks(range(1, len(labels) + 1), [f"{m}\n(n={len(d)})" for m, d in zip(labels, data)])
        for patch, m in zip(box["boxes"], labels):
            patch.set_facecolor(_color(m, labels.index(m)))
            patch.set_alpha(0.5)
        lo = min(min(d) for d in data)
        hi = max(max(d) for d in data)
        if lo > 0 and hi / lo > 10:
            ax.set_yscale("log")
        ax.set_ylabel("RMSE [m]")
        ax.set_title(f"{group}: RMSE per trial (n = trials, a 0-outlier trial counted per pairing)")
        ax.grid(True, axis="y", lw=0.3)
        fig.tight_layout()
        path = out_dir / f"rmse_boxplot_{_slug(group)}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def plot_median_vs_outliers(med: Mapping[str, Mapping[str, Mapping[str, Mapping[int, float]]]],
                            out_dir: Path) -> List[Path]:
    """Median RMSE against the number of outliers, one panel per policy, log scale (Fig. 4 bottom)."""
    plt = _pyplot()
    written = []
    for group in sorted(med, key=_group_sort):
        pols = sorted(med[group], key=_policy_sort)
        fig, axes = plt.subplots(1, len(pols), figsize=(3.6 * len(pols), 3.6), squeeze=False, sharey=True)
        for ax, pol in zip(axes.flat, pols):
            for k, mode in enumerate(sorted(med[group][pol], key=_mode_sort)):
                pts = sorted(med[group][pol][mode].items())
                ax.plot([n for n, _ in pts], [v for _, v in pts], "o-", color=_color(mode, k), label=mode, ms=4)
            ax.set_yscale("log")
            ax.set_title(f"{group}, {pol}")
            ax.set_xlabel("false loop closures")
            ax.grid(True, which="both", lw=0.3)
        axes.flat[0].set_ylabel("median RMSE [m]")
        axes.flat[0].legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / f"median_rmse_vs_outliers_{_slug(group)}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def plot_trajectories(records: Sequence[Mapping[str, Any]], poses: Mapping[str, Mapping[str, np.ndarray]],
                      out_dir: Path) -> List[Path]:
    """Final trajectories of every mode over the ground truth, one plot per dataset (and for
    injected sets, per policy at 0 and the largest count): Figs. 2 and 6."""
    plt = _pyplot()
    by: Dict[Tuple[str, str, int], Dict[str, Tuple[Mapping[str, Any], Mapping[str, np.ndarray]]]] = defaultdict(dict)
    for r in records:
        arrays = poses.get(r["key"])
        if arrays is None:
            continue
        slot = by[(r["dataset"], r["policy"], r["outliers"])]
        label = mode_label(r)
        if label not in slot or r["seed"] < slot[label][0]["seed"]:
            slot[label] = (r, arrays)
    largest: Dict[Tuple[str, str], int] = defaultdict(int)
    for d, pol, n in by:
        largest[(d, pol)] = max(largest[(d, pol)], n)
    written = []
    for (dataset, pol, n), modes in sorted(by.items()):
        if n and n != largest[(dataset, pol)]:
            continue
        fig, ax = plt.subplots(figsize=(6.0, 5.6))
        gt = next((a["gt"] for _, a in modes.values() if len(a["gt"])), None)
        if gt is not None:
            ax.plot(gt[:, 0], gt[:, 1], color="c", lw=3.0, alpha=0.45, label="ground truth")
        for k, mode in enumerate(sorted(modes, key=_mode_sort)):
            r, a = modes[mode]
            xy = a["xy"]
            if len(xy):
                ax.plot(xy[:, 0], xy[:, 1], color=_color(mode, k), lw=0.8,
                        label=f"{mode} ({_f(r['rmse_m'])} m)")
        what = f", {n} {pol} outliers" if n else ""
        ax.set_title(f"{dataset}{what}", fontsize=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7, loc="best")
        ax.grid(True, lw=0.3)
        fig.tight_layout()
        suffix = f"_{pol}_{n}" if n else ""
        path = out_dir / f"trajectories_{_slug(dataset)}{suffix}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


# ----------------------------------------------------------------------------------- report


def report(results_jsonl: os.PathLike | str, out_dir: os.PathLike | str,
           poses_dir: Optional[os.PathLike | str] = None) -> List[Path]:
    """Write the tables and plots for ``results_jsonl`` into ``out_dir``; the files written."""
    records = read_results(results_jsonl)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stats = cells(records)
    med = medians_by_outliers(records)
    t3, t4, tb = table_iii(stats), table_iv(stats), table_by_outliers(med)
    ta, tf, tm = table_accepted(stats), failures(records), table_mean_error(stats)
    tv = table_vs_outlier_free(vs_outlier_free(medians_by_outliers(records, np.mean)))
    t3 = "\n".join(t for t in (t3, tm) if t)
    (out / "table_iii.md").write_text(t3)
    (out / "table_iv.md").write_text(t4)
    plots = plot_boxplots(records, out) + plot_median_vs_outliers(med, out)
    plots += plot_trajectories(records, load_poses(poses_dir or poses_dir_for(results_jsonl)), out)
    total = sum(r.get("time_s", 0.0) for r in records)
    head = [f"# Evaluation report: `{Path(results_jsonl).name}`", "",
            f"{len(records)} trials, {total:.0f} s of trial time in all.", ""]
    images = ["## Plots", ""] + [f"![{p.stem}]({p.name})" for p in plots] + [""]
    body = "\n".join(t for t in (t3, t4, ta, tb, tv, tf) if t)
    (out / "report.md").write_text("\n".join(head) + "\n" + body + "\n" + "\n".join(images))
    return [out / "report.md", out / "table_iii.md", out / "table_iv.md"] + plots
