"""End to end: backend_node as a subprocess on a private ROS domain, fed a stream as fast as
possible, must reproduce the offline run (`evaluation.run.run_stream`) of the same stream."""
from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import pytest

from robust_backend.tools import live_run as H

pytest.importorskip("rclpy")
if H.executable("backend_node") is None:
    pytest.skip("backend_node not installed (pip install -e . --no-deps)", allow_module_level=True)

from msg_adapters.types import rclpy_types  # noqa: E402
from robust_backend.datasets import synthetic  # noqa: E402
from robust_backend.datasets.stream import robot_stream  # noqa: E402
from robust_backend.evaluation.metrics import position_rmse  # noqa: E402
from robust_backend.evaluation.run import run_stream  # noqa: E402
from robust_backend.evaluation.sources import as_received  # noqa: E402
from robust_backend.core.graph import BackendSettings  # noqa: E402
from robust_backend.robust import MODES, State  # noqa: E402

FAST = H.FAST


# name -> dataset_to_bag arguments (ring and manhattan are skipped when the shared datasets are absent)
WORLDS = {
    "ring": ["ring"],
    "synthetic_grid+100": ["synthetic_grid", "--outliers", "100", "--policy", "random", "--seed", "1"],
    "manhattan+100": ["manhattan", "--outliers", "100", "--policy", "random", "--seed", "1"],
}
TIMEOUT = {"manhattan+100": 600.0}  # s for the node to finish (sc took 176 s at load 8); default 90


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> Dict[str, Any]:
    return {"dir": tmp_path_factory.mktemp("bags")}


def _bag(bags, name):
    """The world's bag (made once with the dataset_to_bag console script) and its contents."""
    if name not in bags:
        import subprocess

        from robust_backend.datasets.bag_source import read_bag

        out = bags["dir"] / name.replace("+", "_")
        proc = subprocess.run([H.executable("dataset_to_bag"), *WORLDS[name], str(out), "--quiet"],
                              capture_output=True, text=True, timeout=120)
        bags[name] = (out, read_bag(out)) if proc.returncode == 0 else proc.stderr
    if isinstance(bags[name], str):
        pytest.skip(f"no bag for {name}: {bags[name].strip()}")
    return bags[name]


def run_live(stream, mode: str, tmp_path: Path, messages=None, params: Optional[Dict[str, Any]] = None,
             timeout: float = 90.0, n_lc: Optional[int] = None, before_stop=None, bag: Optional[Path] = None):
    """H.run_live, asserting that the node finished and play_bag succeeded."""
    run = H.run_live(stream, mode, tmp_path, messages=messages, params=params, timeout=timeout, n_lc=n_lc,
                     before_stop=before_stop, bag=bag)
    assert run.finished, f"node did not finish; diagnostics {run.recording.diagnostics}\n{run.log[-3000:]}"
    assert "play_bag exited" not in run.player_log, run.player_log
    return run.recording, run.log, run.returncode, run.elapsed, run.order, run.extra


def _offline(stream, mode: str):
    return run_stream(stream, mode, BackendSettings())


#: Manhattan + 100 checks the live path at scale in the modes whose mechanisms differ there: consensus and
#: rrr (decisions revised and revoked, finish rounds) and mm and dcs (robust factors). gauss and sc add their
#: factors through the same path as dcs (sc with a switch variable each) and are checked on the two smaller
#: worlds; at Manhattan's scale they took 74 s and 67 s of the suite (session 19).
AT_SCALE = ("consensus", "dcs", "mm", "rrr")
CASES = [pytest.param(world, mode, id=f"{world}-{mode}",
                      marks=[pytest.mark.long] if world.startswith("manhattan") else [])
         for world in WORLDS for mode in sorted(MODES) if not world.startswith("manhattan") or mode in AT_SCALE]


@pytest.mark.parametrize(("world_name", "mode"), CASES)
def test_live_matches_offline(bags, world_name, mode, tmp_path):
    bag, source = _bag(bags, world_name)
    stream = source.stream  # the edges exactly as the node decodes them
    offline = _offline(stream, mode)
    rec, log, rc, elapsed, order, _ = run_live(stream, mode, tmp_path, bag=bag,
                                               timeout=TIMEOUT.get(world_name, 90.0))
    assert rc == 0, log[-2000:]
    assert "Traceback" not in log

    # (a) every keyframe, RMSE as offline
    live_poses = H.final_poses(rec, order)
    assert len(live_poses) == len(offline.poses) == len(order)
    align = not source.ground_truth_in_graph_frame
    live_rmse = position_rmse(live_poses, source.ground_truth, align=align)
    offline_rmse = position_rmse(offline.poses, source.ground_truth, align=align)
    tolerance = 0.01 if mode == "gauss" else 0.05
    assert live_rmse == pytest.approx(offline_rmse, rel=tolerance, abs=1e-6)

    # (b) every loop closure got a decision on the accepted/rejected topics, the same as offline
    keys = H.decision_keys(stream)
    live = H.final_decisions(rec, keys)
    offline_accepted = {i: d.state is State.ACCEPTED for i, d in offline.backend.decisions.items()}
    assert set(live) == set(offline_accepted), "loop closures without a decision message"
    same = sum(live[i] == offline_accepted[i] for i in offline_accepted) / max(1, len(offline_accepted))
    assert same >= (1.0 if mode == "gauss" else 0.99)
    d = rec.diagnostics
    assert int(d["loop_closures_accepted"]) == sum(live.values())
    assert int(d["loop_closures_pending"]) == 0
    max_diff = max(float(np.hypot(*(np.asarray(live_poses[k].translation()) - np.asarray(p.translation()))))
                   for k, p in offline.poses.items())
    print(f"\n{world_name}/{mode}: live RMSE {live_rmse:.4f} m, offline {offline_rmse:.4f} m, max |dp| {max_diff:.2e} m,"
          f" updates {d['updates']} (offline {offline.result.updates}), same decisions {same:.4f}, {elapsed:.1f} s")
    # same groups, same iSAM2 operations: the live estimate is the offline one
    assert max_diff < 1e-6, f"live and offline estimates differ by {max_diff} m (grouping?)"


# ----------------------------------------------------------------- bad input
def _bad_messages(types, lc_template, odometry_template) -> List[Tuple[str, Any]]:
    """(expected reason, message) for each kind of malformed edge."""
    from copy import deepcopy

    def variant(msg, **changes):
        m = deepcopy(msg)
        for path, value in changes.items():
            obj = m
            parts = path.split(".")
            for p in parts[:-1]:
                obj = getattr(obj, p)
            setattr(obj, parts[-1], value)
        return m

    cov = np.array(lc_template.pose.covariance, dtype=float)
    non_pd = cov.copy()
    non_pd[0] = -1.0
    return [
        ("not_finite", variant(lc_template, **{"pose.pose.position.x": math.nan})),
        ("not_positive_definite", variant(lc_template, **{"pose.covariance": non_pd})),
        ("unknown_keyframe", variant(lc_template, **{"header.frame_id": "-5"})),
        ("future_keyframe", variant(lc_template, **{"header.frame_id": "99999"})),
        ("self_loop", variant(lc_template, child_frame_id=lc_template.header.frame_id)),
        ("duplicate", deepcopy(lc_template)),
        ("bad_frame_id", variant(lc_template, child_frame_id="keyframe seven")),
        ("bad_quaternion", variant(odometry_template, **{"pose.pose.orientation.w": 3.0})),
    ]


def test_malformed_edges_are_refused_once_and_change_nothing(tmp_path):
    dataset = synthetic.generate("synthetic_ring")
    stream = robot_stream(dataset)
    types = rclpy_types()
    clean = H.stream_messages(stream, types)
    # insert the bad ones after the first loop closure (the duplicate repeats it)
    first_lc = next(i for i, (is_lc, _) in enumerate(clean) if is_lc)
    lc_msg = clean[first_lc][1]
    odo_msg = clean[first_lc - 1][1]
    bad = _bad_messages(types, lc_msg, odo_msg)
    messages = clean[:first_lc + 1] + [(reason != "bad_quaternion", m) for reason, m in bad] + clean[first_lc + 1:]
    offline = _offline(as_received(stream), "gauss")  # the edges as the node decodes them

    def save(ros):
        return _call_trigger(ros, "/backend_node/save")

    rec, log, rc, _, order, saved = run_live(stream, "gauss", tmp_path, messages=messages,
                                             params={"output_dir": str(tmp_path / "out")}, before_stop=save)
    assert rc == 0 and "Traceback" not in log
    for reason, _ in bad:
        lines = [ln for ln in log.splitlines() if f"[{reason}]" in ln]
        assert len(lines) == 1, (reason, lines)
        assert "WARN" in lines[0]
        assert rec.diagnostics.get(f"rejected_edges.{reason}") == "1", (reason, rec.diagnostics)
    live_poses = H.final_poses(rec, order)
    assert len(live_poses) == len(offline.poses)
    for k, pose in offline.poses.items():
        assert np.allclose(np.asarray(live_poses[k].translation()), np.asarray(pose.translation()), atol=1e-6), k

    # ~/save: a g2o that reads back, and the decisions beside it
    assert saved is not None and saved.success, saved
    g2o_path, json_path = saved.message.split()
    from robust_backend.datasets.readers import read_g2o

    graph = read_g2o(g2o_path)
    assert graph.num_poses == len(offline.poses)
    assert len(graph.loop_closures) == len(offline.backend.loop_closures)
    doc = json.loads(Path(json_path).read_text())
    assert [lc["state"] for lc in doc["loop_closures"]] == ["accepted"] * len(offline.backend.loop_closures)


def _call_trigger(ros, name: str, timeout: float = 10.0):
    from std_srvs.srv import Trigger

    client = ros.node.create_client(Trigger, name)
    try:
        if not client.wait_for_service(timeout_sec=timeout):
            return None
        future = client.call_async(Trigger.Request())
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.02)
        return future.result()
    finally:
        ros.node.destroy_client(client)


def _set_parameter(ros, name: str, value) -> Any:
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    client = ros.node.create_client(SetParameters, "/backend_node/set_parameters")
    try:
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()]))
        deadline = time.monotonic() + 10.0
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.02)
        return future.result().results[0]
    finally:
        ros.node.destroy_client(client)


def test_parameters_services_and_sigterm(tmp_path):
    dataset = synthetic.generate("synthetic_ring")
    stream = robot_stream(dataset)

    def poke(ros):
        results = {
            "bad_range": _set_parameter(ros, "publish_period", -1.0),
            "read_only": _set_parameter(ros, "mode", "sc"),
            "wrong_type": _set_parameter(ros, "flush_timeout", "soon"),
            "good": _set_parameter(ros, "publish_period", 0.1),
        }
        results["reset"] = _call_trigger(ros, "/backend_node/reset")
        ros.wait_until(lambda r: r.paths and len(r.paths[-1][1].poses) == 0, 5.0)
        results["path_after_reset"] = len(ros.snapshot().paths[-1][1].poses)
        return results

    domain_log = tmp_path
    rec, log, rc, _, order, results = run_live(stream, "gauss", domain_log, before_stop=poke)
    assert not results["bad_range"].successful and results["bad_range"].reason
    assert not results["read_only"].successful
    assert not results["wrong_type"].successful
    assert results["good"].successful
    assert results["reset"].success and results["path_after_reset"] == 0


def test_bad_startup_values_exit_non_zero(tmp_path):
    import subprocess

    exe = H.executable("backend_node")
    env = H.ros_env(H.private_domain())
    for args, needle in [(["-p", "mode:=nonsense"], "mode"), (["-p", "dim:=4"], "dim"),
                         (["-p", "flush_timeout:=-1.0"], "flush_timeout"), (["-p", "sc.xi:=0.0", "-p", "mode:=sc"], "sc.xi")]:
        if "sc" not in MODES and "sc.xi:=0.0" in args:
            continue
        proc = subprocess.run([exe, "--ros-args", "--params-file", str(H.CONFIG), *args], env=env,
                              capture_output=True, text=True, timeout=30)
        assert proc.returncode != 0, args
        out = proc.stdout + proc.stderr
        assert needle in out and "Traceback" not in out, out


def test_sigterm_is_a_clean_exit(tmp_path):
    domain = H.private_domain()
    node = H.NodeProcess(domain, {"mode": "gauss", **FAST}, tmp_path / "node.log")
    ros = H.Ros(domain)
    try:
        ros.publishers(10)
        ros.wait_for_node()
    finally:
        ros.close()
    rc = node.stop(signal.SIGTERM)
    assert rc == 0 and "Traceback" not in node.log(), node.log()


def test_a_lost_odometry_message_does_not_end_the_map(tmp_path):
    """One odometry message of the grid world never sent (a sample DDS lost): the node holds what
    continues from it, bridges the gap after hold_timeout with one odometry_gap warning, and the path
    has every keyframe; nothing is refused."""
    from robust_backend.core.edges import EdgeKind

    stream = robot_stream(synthetic.generate("synthetic_grid"))
    messages = H.stream_messages(stream)
    odometry = [i for i, (is_lc, _) in enumerate(messages) if not is_lc]
    lost = odometry[len(odometry) // 2]
    lost_edge = [e for e in stream.edges if e.kind is EdgeKind.ODOMETRY][len(odometry) // 2]
    del messages[lost]
    run = H.run_live(stream, "gauss", tmp_path, messages=messages, params={"hold_timeout": 2.0}, timeout=120.0)
    assert run.finished, run.log[-3000:]
    d = run.recording.diagnostics
    assert d["odometry_gaps"] == "1" and d["keyframes"] == str(len(run.order))
    assert len(run.recording.paths[-1][1].poses) == len(run.order)
    assert not [k for k, v in d.items() if k.startswith("rejected_edges.") and v != "0"], d
    gap = [line for line in run.log.splitlines() if "odometry_gap" in line]
    assert len(gap) == 1 and f"keyframe {lost_edge.source}" in gap[0] and "WARN" in gap[0], gap
    assert run.returncode == 0 and "ERROR" not in run.log


def test_a_robot_carried_unseen_is_placed_by_its_loop_closures_live(tmp_path):
    """The grid world with keyframes 151-169 never sent (the robot carried 15 m, odometry going on
    from keyframe 170) + 100 random outliers, into the node in consensus: after hold_timeout one
    odometry_gap warning, a step the map does not know, and the loop closures across the gap place
    the rest: the live RMSE is the offline one's (run_stream bridges the same way) and within 5 % of
    the whole world's, no outlier taken (until session 21 a 1 m bridge held the rest at the old
    head: offline 23 m)."""
    from test_gaps import HEAD, NEXT, _carried_grid
    from robust_backend.core.edges import EdgeKind
    from robust_backend.datasets.outliers import inject

    world, carried = _carried_grid()
    stream = as_received(robot_stream(inject(carried, 100, "random", seed=1)))
    offline = run_stream(stream, "consensus", BackendSettings(), {}, ground_truth=carried.ground_truth)
    whole = run_stream(robot_stream(world), "gauss", BackendSettings(), {}, ground_truth=world.ground_truth)
    known = set(carried.ground_truth)  # an outlier naming an unseen keyframe is refused (unknown_keyframe)
    n_lc = sum(e.kind is EdgeKind.LOOP_CLOSURE and e.source in known and e.target in known for e in stream.edges)
    run = H.run_live(stream, "consensus", tmp_path, params={"hold_timeout": 2.0}, timeout=120.0, n_lc=n_lc)
    assert run.finished, run.log[-3000:]
    assert run.recording.diagnostics["odometry_gaps"] == "1"
    gap = [line for line in run.log.splitlines() if "odometry_gap" in line]
    assert len(gap) == 1 and f"keyframe {HEAD}" in gap[0] and f"keyframe {NEXT}" in gap[0], gap
    live_poses = H.final_poses(run.recording, run.order)
    live_rmse = position_rmse(live_poses, carried.ground_truth)
    assert offline.gaps == [(HEAD, NEXT)] and offline.result.false_accepted == 0
    assert live_rmse == pytest.approx(offline.result.rmse_m, rel=0.05)
    assert live_rmse < 1.05 * whole.result.rmse_m, (live_rmse, whole.result.rmse_m)
    assert run.returncode == 0 and "Traceback" not in run.log


def test_a_modes_warning_reaches_the_node_log(tmp_path):
    """consensus fed a world whose covariances are stated 4000x too small (test_consensus's): its
    one "covariances look too small" warning comes out as the node's own WARN line (rclpy, so
    /rosout), and the node goes on and decides every loop closure."""
    from test_consensus import _overconfident_grid

    stream = robot_stream(_overconfident_grid(100))
    rec, log, rc, _, _, _ = run_live(stream, "consensus", tmp_path, timeout=120.0)
    assert rc == 0 and "Traceback" not in log, log[-3000:]
    lines = [ln for ln in log.splitlines() if "consensus.noise_scale" in ln]
    assert len(lines) == 1 and "[WARN]" in lines[0] and "[backend_node]" in lines[0], lines


def test_a_3d_stream_runs_a_3d_node_and_matches_offline(tmp_path):
    """The helix world (3D, climbing 3 m) + 30 random outliers, through H.run_live with no ``dim``
    given: the node runs at the stream's dim 3 (until session 37 at the node's default 2, which
    reads x, y and yaw alone: grid3D_small's live runs were a flattened graph, 374 outliers
    taken against offline's 1), and its path and decisions are the offline run's."""
    from robust_backend.datasets.outliers import inject

    world = inject(synthetic.helix_world(), 30, "random", seed=1)
    stream = robot_stream(world)
    offline = run_stream(stream, "consensus", BackendSettings(dim=3), {}, ground_truth=world.ground_truth)
    rec, log, rc, _, order, _ = run_live(stream, "consensus", tmp_path, timeout=120.0)
    assert rc == 0 and "Traceback" not in log, log[-3000:]
    assert rec.diagnostics["dim"] == "3"
    live_poses = H.final_poses(rec, order, 3)
    heights = [float(p.translation()[2]) for p in live_poses.values()]
    assert max(heights) - min(heights) > 2.5, "the path is flat: a 2D graph"
    worst = max(float(np.linalg.norm(live_poses[k].translation() - p.translation())) for k, p in offline.poses.items())
    assert worst < 1e-6, f"live and offline estimates differ by {worst} m"
    offline_accepted = {i: d.state is State.ACCEPTED for i, d in offline.backend.decisions.items()}
    assert H.final_decisions(rec, H.decision_keys(stream), 3) == offline_accepted
    assert offline.result.false_accepted == 0
