"""Sweeps: protocol expansion, the process pool against a real local Dask cluster, kill + resume,
and the report. Real trials on the project's synthetic worlds (no benchmark data needed)."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
import pytest

from robust_backend.datasets import synthetic
from robust_backend.datasets.outliers import inject
from robust_backend.core.edges import Edge, EdgeKind
from robust_backend.evaluation import consistency, paper_numbers, report, sweep

REPO = Path(__file__).resolve().parents[1]

#: the tiny sweep every test here shares: 2 synthetic worlds x {gauss, dcs} x (0 + 20 outliers
#: random / group) x seed 1 = 12 trials, about a minute of CPU
TINY_ARGS = ["--protocol", "quick", "--datasets", "synthetic_grid,synthetic_ring", "--modes", "gauss,dcs",
             "--outliers-counts", "0,20", "--policies", "random,group", "--seeds", "1"]


def tiny_specs(data_dir=None, warn=None):
    return sweep.expand(sweep.QUICK, modes=["gauss", "dcs"], datasets=["synthetic_grid", "synthetic_ring"],
                        policies=["random", "group"], outliers=[0, 20], seeds=[1], data_dir=data_dir, warn=warn)


def deterministic_lines(path: Path):
    """The file's lines, in file order, less the wall-clock fields."""
    return [sweep.comparable(json.loads(line)) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def pool_results(tmp_path_factory) -> Path:
    """The tiny sweep, uninterrupted, in a local process pool of 2 workers."""
    path = tmp_path_factory.mktemp("pool") / "tiny.jsonl"
    summary = sweep.run_sweep(tiny_specs(), path, workers=2, quiet=True)
    assert (summary.total, summary.ran, summary.skipped, summary.failed) == (12, 12, 0, [])
    return path


# ------------------------------------------------------------------------------- protocols


def test_tiny_sweep_keys():
    specs = tiny_specs()
    keys = [s.key for s in specs]
    assert len(keys) == len({k.id for k in keys}) == 12
    # 0 outliers: one trial per (dataset, mode), policy and seed dropped from the key
    zero = [k for k in keys if k.outliers == 0]
    assert len(zero) == 4 and all(k.policy == "" and k.seed == 0 for k in zero)
    assert {k.group_size for k in keys if k.policy == "group"} == {10}
    assert {k.group_size for k in keys if k.policy == "random"} == {0}


def test_explicit_datasets_expand_alike_with_and_without_benchmark_data(tmp_path):
    """Naming the synthetic worlds gives the same 12 trials on a machine without the benchmark
    sets: the protocol's stand-ins (Ring -> synthetic_ring, a set run as it is) do not take away
    their outlier axes, and nothing is said about absent sets."""
    messages = []
    without = tiny_specs(data_dir=str(tmp_path), warn=messages.append)
    assert [s.key.id for s in without] == [s.key.id for s in tiny_specs()]
    assert messages == []


def test_paper_protocol_counts():
    """720 trials per synthetic set and mode as the paper (the 0-outlier trial runs once and
    counts 120 times), RRR on City10000 once per pairing, 45 real sets."""
    specs = sweep.expand(sweep.PAPER, modes=["sc", "rrr"], stand_ins=False)
    by = {}
    for s in specs:
        by.setdefault((s.key.dataset, s.key.mode), []).append(s.key)
    assert len(by[("manhattan", "sc")]) == 1 + 5 * 4 * 30
    assert len(by[("city10000", "rrr")]) == 1 + 5 * 4
    assert sum(1 for (d, m) in by if m == "sc" and d.startswith("bicocca/")) == 41
    assert len(specs) == 2 * (601 + 45) + 601 + 21
    assert all(k.params == (("rrr.odometry_rate", 0.0),) for k in by[("manhattan", "rrr")])
    records = [{"dataset": k.dataset, "mode": k.mode, "outliers": k.outliers, "policy": k.policy, "seed": k.seed,
                "params": dict(k.params)} for k in by[("manhattan", "sc")]]
    assert sum(report.weights(records)) == 720


def test_quick_protocol_trials():
    specs = sweep.expand(sweep.QUICK, stand_ins=False)
    keys = [s.key for s in specs]
    from robust_backend.robust import MODES

    n = len(MODES)  # every mode (consensus since issue 22)
    assert len(keys) == 4 * 2 * (n - 1) + 4 + 7 * n  # Manhattan (RRR only at 100), 7 real-world / ring sets
    assert not [k for k in keys if k.mode == "rrr" and k.outliers > 100]
    assert {k.outliers for k in keys if k.dataset == "manhattan" and k.mode == "sc"} == {100, 1000}
    # an explicit count lifts RRR's cap; one trial of every (dataset, mode) first, longest first
    lifted = sweep.expand(sweep.QUICK, modes=["rrr"], datasets=["manhattan"], outliers=[1000], stand_ins=False)
    assert [s.key.outliers for s in lifted] == [1000] * 4
    order = [s.key for s in sweep.longest_first(specs)]
    assert (order[0].dataset, order[0].mode) == ("manhattan", "rrr")
    first_round = order[:8 * n]
    assert len({(k.dataset, k.mode) for k in first_round}) == 8 * n and first_round[-1].dataset == "ring"
    assert all(k.dataset == "manhattan" for k in order[8 * n:])


def test_consensus_protocol_counts_and_its_table():
    """Issue 22's matrix: 5 sets x (1 + 2 counts x 4 policies x 3 seeds) + 43 real sets per mode; the
    report's table divides the seeds' mean RMSE by gauss's outlier-free one and marks a cell above 5 %."""
    specs = sweep.expand(sweep.CONSENSUS, modes=["consensus"], stand_ins=False)
    assert len(specs) == 5 * (1 + 2 * 4 * 3) + 43
    assert {s.key.seed for s in specs if s.key.dataset == "sphere2500" and s.key.outliers} == {1, 2, 3}
    rows = [("gauss", 0, "", 1.0), ("consensus", 0, "", 1.0), ("consensus", 100, "local", 1.02),
            ("consensus", 100, "local", 1.10), ("consensus", 100, "random", 1.01)]
    records = [{"dataset": "manhattan", "mode": m, "outliers": n, "policy": p, "rmse_m": r, "params": {}}
               for m, n, p, r in rows]
    ratios = report.vs_outlier_free(report.medians_by_outliers(records, np.mean))
    assert ratios["Manhattan"]["local"]["consensus"][100] == pytest.approx(1.06)
    table = report.table_vs_outlier_free(ratios)
    assert "(1 of 2 cells within 5 %)" in table
    assert "| local | consensus | 1.060 **over** |" in table and "| random | consensus | 1.010 |" in table


def test_quick_protocol_uses_stand_ins_without_data(tmp_path):
    messages = []
    specs = sweep.expand(sweep.QUICK, data_dir=str(tmp_path), warn=messages.append)
    datasets = {s.key.dataset for s in specs}
    assert datasets == {"synthetic_grid", "synthetic_ring"}
    assert any("manhattan" in m and "synthetic_grid" in m for m in messages)
    assert any(s.key.outliers > 0 for s in specs if s.key.dataset == "synthetic_grid")


# --------------------------------------------------------------------------- pool vs Dask


def test_pool_results_are_scored_and_sorted(pool_results):
    records = [json.loads(line) for line in pool_results.read_text().splitlines()]
    assert [r["key"] for r in records] == sorted(r["key"] for r in records)
    by = {(r["dataset"], r["mode"], r["policy"], r["outliers"]): r for r in records}
    for policy in ("random", "group"):
        gauss, dcs = by[("synthetic_grid", "gauss", policy, 20)], by[("synthetic_grid", "dcs", policy, 20)]
        assert gauss["recall"] == 0.0 and gauss["rmse_m"] > 1.0  # least squares keeps every outlier
        assert dcs["recall"] >= 0.9 and dcs["rmse_m"] < 0.5 * gauss["rmse_m"]
    assert all(math.isfinite(r["rmse_m"]) and r["time_s"] > 0 for r in records)
    # trajectories of the first seed of every (dataset, mode, policy, outliers) for the plots
    assert len(sweep.load_poses(sweep.poses_dir_for(pool_results))) == 12


def test_dask_local_cluster_gives_the_pool_results(pool_results, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        path = tmp_path / "dask.jsonl"
        summary = sweep.run_sweep(tiny_specs(), path, scheduler=cluster.scheduler_address, quiet=True)
    assert (summary.ran, summary.failed) == (12, [])
    assert sweep.diff_results(pool_results, path) == []
    assert deterministic_lines(path) == deterministic_lines(pool_results)


# --------------------------------------------------------------------------- kill + resume


def _lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def test_killed_sweep_resumes_to_the_same_file(pool_results, tmp_path):
    path = tmp_path / "killed.jsonl"
    cmd = [sys.executable, "-m", "robust_backend.tools.evaluate", *TINY_ARGS, "--workers", "1",
           "--results", str(path)]
    err = open(tmp_path / "stderr.txt", "w+")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while _lines(path) < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its pool worker, no clean-up
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    written = len(sweep.read_results(path))
    assert 3 <= written < 12
    err.seek(0)
    progress = err.read()
    assert "trials" in progress and "left ~" in progress

    summary = sweep.run_sweep(tiny_specs(), path, workers=2, quiet=True)  # the same sweep again
    assert (summary.skipped, summary.ran, summary.failed) == (written, 12 - written, [])
    assert sweep.diff_results(pool_results, path) == []
    assert deterministic_lines(path) == deterministic_lines(pool_results)
    # the CLI says the same, and a third run has nothing left to do
    out = subprocess.run([sys.executable, "-m", "robust_backend.tools.evaluate", "compare", str(pool_results),
                          str(path)], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0 and "same results" in out.stdout
    assert sweep.run_sweep(tiny_specs(), path, quiet=True).ran == 0


def test_torn_last_line_is_dropped_and_rerun(pool_results, tmp_path):
    lines = pool_results.read_text().splitlines()
    path = tmp_path / "torn.jsonl"
    path.write_text("\n".join(lines[:5]) + "\n" + lines[5][: len(lines[5]) // 2])  # a kill mid-write
    assert len(sweep.read_results(path)) == 5
    f = sweep.ResultsFile(path)
    f.close()
    assert path.read_text() == "\n".join(lines[:5]) + "\n"
    assert len(f.done) == 5


def test_bad_parameter_is_refused_before_the_sweep():
    with pytest.raises(ValueError, match="dcs.nonexistent"):
        sweep.expand(sweep.QUICK, modes=["dcs"], datasets=["synthetic_ring"], params={"dcs.nonexistent": 1})


def test_failed_trial_is_listed_and_left_out_of_the_rmse(pool_results, tmp_path):
    """A trial's own exception is its result (written, so not retried); the report counts it."""
    key = sweep.make_key("synthetic_ring", "dcs", "local", 20, 1)
    dataset = sweep._base_dataset("synthetic_ring", None)
    from robust_backend.evaluation.sources import dataset_input

    trial = dataset_input(dataset, 20, "local", 1, 0)
    try:
        raise RuntimeError("\nIndeterminate linear system detected while working near variable x7")
    except RuntimeError as err:
        record = sweep.failed_record(key, trial, err)
    assert math.isnan(record["rmse_m"]) and record["key"] == key.id
    assert record["error"] == "RuntimeError: Indeterminate linear system detected while working near variable x7"
    path = tmp_path / "with_failure.jsonl"
    path.write_text(pool_results.read_text() + sweep.canonical_line(record) + "\n")
    report.report(path, tmp_path)
    t3 = (tmp_path / "table_iii.md").read_text()
    row = next(line for line in t3.splitlines() if line.startswith("| synthetic_ring | dcs")
               or line.startswith("| synthetic_ring | **dcs**"))
    assert "| 6 (1 failed) |" in row  # the 0-outlier trial now stands for 3 pairings
    ours = [r["rmse_m"] for r in sweep.read_results(pool_results) if r["dataset"] == "synthetic_ring"
            and r["mode"] == "dcs" for _ in range(3 if r["outliers"] == 0 else 1)]
    mean = float(row.strip("|").split("|")[4].strip(" *"))
    assert mean == pytest.approx(sum(ours) / 5, abs=0.006)
    assert "Indeterminate linear system" in (tmp_path / "report.md").read_text()


# ---------------------------------------------------------------------------------- report


def test_report_tables_and_plots(pool_results, tmp_path):
    out = tmp_path / "report"
    proc = subprocess.run([sys.executable, "-m", "robust_backend.tools.evaluate", "report", str(pool_results),
                           "--output", str(out)], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    t3 = (out / "table_iii.md").read_text()
    records = sweep.read_results(pool_results)
    # our mean RMSE for synthetic_grid / dcs: the 0-outlier trial counts once per (policy, seed) pairing
    grid = [r for r in records if r["dataset"] == "synthetic_grid" and r["mode"] == "dcs"]
    rmse = [r["rmse_m"] for r in grid for _ in range(2 if r["outliers"] == 0 else 1)]
    row = next(line for line in t3.splitlines() if line.startswith("| synthetic_grid | **dcs**"))
    cols = [c.strip() for c in row.strip("|").split("|")]
    assert cols[2] == "4" and float(cols[4].strip("*")) == pytest.approx(sum(rmse) / 4, abs=0.006)
    # the paper's rows are beside ours: Manhattan SC mean 1.36 (best), Bicocca RRR 1.64 (best)
    man = next(line for line in t3.splitlines() if line.startswith("| Manhattan | sc"))
    assert "**1.36** ☆" in man and "26.42" in man
    assert "**1.64** ☆" in next(line for line in t3.splitlines() if line.startswith("| Bicocca | rrr"))
    t4 = (out / "table_iv.md").read_text()
    assert "| synthetic_grid | dcs | 2 |" in t4 and "99.69 | 99.54" in t4
    # the ceiling column: the oracle recall of the same draws, recomputed here from the generator
    noisy = [r for r in grid if r["outliers"] > 0]
    for r in noisy:  # counted when the trial ran: the same as drawing its outliers again
        drawn = inject(synthetic.generate("synthetic_grid", seed=0), r["outliers"], r["policy"],
                       group_size=r["group_size"] or sweep.GROUP_SIZE, perfect=r["perfect"], seed=r["seed"])
        assert r["consistent_outliers"] == consistency.consistent_outliers(drawn)
    want = 100.0 * sum(consistency.recall_ceiling(r) for r in noisy) / len(noisy)
    dcs4 = next(line for line in t4.splitlines() if line.startswith("| synthetic_grid | dcs"))
    assert float(dcs4.strip("|").split("|")[5]) == pytest.approx(want, abs=0.006)
    names = {p.name for p in out.glob("*.png")}
    assert {"rmse_boxplot_synthetic_grid.png", "median_rmse_vs_outliers_synthetic_grid.png",
            "trajectories_synthetic_ring.png", "trajectories_synthetic_grid_random_20.png"} <= names
    assert all((out / n).stat().st_size > 5000 for n in names)
    md = (out / "report.md").read_text()
    assert "![rmse_boxplot_synthetic_grid](rmse_boxplot_synthetic_grid.png)" in md


def test_real_sets_get_their_mean_aligned_error_beside_the_paper(pool_results, tmp_path):
    """Bicocca rows (3 variants here) are summed up by each trial's mean aligned error too, the
    statistic of the paper's numbers there; rows without it (synthetic) get no such table row."""
    base = next(r for r in sweep.read_results(pool_results) if r["mode"] == "dcs" and r["outliers"] == 0)
    records = []
    for name, rmse, mean in (("bicocca/0.100", 1.9, 1.5), ("bicocca/0.200", 1.2, 1.1), ("bicocca/0.300", 3.4, 2.9)):
        r = dict(base, dataset=name, mode="rrr", rmse_m=rmse, ate_mean_m=mean)
        r["key"] = sweep.make_key(name, "rrr", r["policy"], 0, r["seed"]).id
        records.append(sweep.canonical_line(r))
    path = tmp_path / "bicocca.jsonl"
    path.write_text(pool_results.read_text() + "\n".join(records) + "\n")
    report.report(path, tmp_path)
    t3 = (tmp_path / "table_iii.md").read_text()
    rmse_part, mean_part = t3.split("## Table III, real sets: mean aligned error")
    assert "| Bicocca | **rrr** ★ | 3 | 1.90 | **2.17** | 3.40 |" in rmse_part
    assert "| Bicocca | rrr | 3 | 1.50 | 1.83 | 2.90 | 1.1 | 1.64 | 2.96 |" in mean_part
    assert "synthetic_ring" not in mean_part
    assert "mean aligned error" in (tmp_path / "report.md").read_text()


def test_consistent_outliers_are_the_ones_that_agree_with_the_ground_truth():
    """An injected edge equal to the true relative pose is consistent (no back-end can reject it
    for a reason), one 3 m off is not; the recall ceiling of a record follows."""
    ds = synthetic.generate("synthetic_grid")
    gt = ds.ground_truth
    info = np.diag([100.0, 100.0, 400.0])
    honest = Edge(3, 40, gt[3].between(gt[40]), info, EdgeKind.LOOP_CLOSURE, 0.0)
    off = Edge(5, 60, gt[5].between(gt[60]).compose(gtsam.Pose2(3.0, 0.0, 0.0)), info, EdgeKind.LOOP_CLOSURE, 0.0)
    n = len(ds.edges)
    spoiled = dataclasses.replace(ds, edges=ds.edges + [honest, off], false_loop_closures=[n, n + 1])
    chi2 = consistency.outlier_chi2(spoiled)
    assert chi2[0] == pytest.approx(0.0, abs=1e-9) and chi2[1] == pytest.approx(900.0, rel=1e-6)
    assert consistency.consistent_outliers(spoiled) == 1
    record = {"dataset": "synthetic_grid", "outliers": 20, "policy": "local", "seed": 1, "group_size": 0, "perfect": True}
    drawn = inject(ds, 20, "local", perfect=True, seed=1)
    assert consistency.recall_ceiling(record) == pytest.approx(1 - consistency.consistent_outliers(drawn) / 20)
    assert math.isnan(consistency.recall_ceiling({**record, "outliers": 0}))


def test_paper_numbers_match_the_papers_text():
    text = (REPO.parent / "shared" / "reference" / "000_eee95ad143523da0.txt")
    if not text.is_file():
        pytest.skip(f"needs the paper's text (looked for {text})")
    body = text.read_text()
    for group, modes in paper_numbers.TABLE_III.items():
        for mode, cell in modes.items():
            for v in cell:
                if v is not None:
                    assert f"{v:g}" in body, (group, mode, v)
    assert paper_numbers.group_of("bicocca/0.250") == "Bicocca"


def test_evaluate_records_gives_one_record_per_mode_and_prints_nothing(capsys):
    """What benchmark scripts call: the records of one evaluate command line, stdout left alone."""
    from robust_backend.tools import evaluate

    records = evaluate.records(["--dataset", "synthetic_ring", "--mode", "gauss", "--mode", "dcs",
                                "--outliers", "5", "--seed", "1"])
    assert [r["mode"] for r in records] == ["gauss", "dcs"]
    assert all(r["outliers"] == 5 and r["poses"] > 0 and math.isfinite(r["rmse_m"]) for r in records)
    assert records[0]["accepted"] == records[0]["loop_closures"]  # gauss takes every loop closure
    assert capsys.readouterr().out == ""
