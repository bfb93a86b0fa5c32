"""`simulate_robot`: a robot for the node's odom input, driving one of the project's synthetic worlds.

Publishes, on the clock of the world (pose i at 1000 + i * step s), in real time or ``--speedup``
times faster:
* ``odom`` (nav_msgs/Odometry, frame ``odom`` -> ``base_link``) at ``--rate`` Hz: the world's
  dead reckoning (its drift), with the covariance a source accumulates;
* ``loop_closures`` (nav_msgs/Odometry) by stamp (``@SEC.NANOSEC`` names): each of the world's
  loop closures once the robot reaches its newer pose, plus ``--false-rate`` x as many false ones
  (``--policy``: random, local, group, localgroup, as the datasets' outliers);
* ``ground_truth`` (nav_msgs/Odometry in ``map``) with every odom message.

  simulate_robot --world synthetic_grid --poses 300 --speedup 10 --false-rate 0.1
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Any, Callable, List, Optional

from msg_adapters import wire
from msg_adapters.odom import odometry_message, pose_message, stamp_name

from ..datasets import outliers, robot_sim, synthetic
from ..datasets.base import Dataset

ODOM_FRAME, BASE_FRAME = "odom", "base_link"


def make_world(name: str, poses: int, false_rate: float, policy: str, seed: int) -> Dataset:
    """The synthetic world (``poses`` of the grid world; the ring has its own size) with false loop closures."""
    world = synthetic.grid_world(seed=seed, num_poses=poses) if name == "synthetic_grid" else synthetic.generate(
        name, seed)
    true = sum(1 for e in world.edges if e.kind.value == "loop_closure")
    count = int(round(false_rate * true))
    if policy in ("group", "localgroup"):
        count -= count % 10
    return outliers.inject(world, count, policy=policy, seed=seed + 1) if count else world


def odom_message(types: Any, sample: robot_sim.Sample) -> Any:
    """The nav_msgs/Odometry of one simulated sample (twist zero)."""
    return odometry_message(types, ODOM_FRAME, BASE_FRAME, sample.stamp, sample.pose, sample.covariance)


def loop_message(types: Any, loop: robot_sim.StampedLoop, dim: int) -> Any:
    """A loop closure by stamp: both ends named ``@SEC.NANOSEC``, stamped at the newer time."""
    return odometry_message(types, stamp_name(loop.time_a), stamp_name(loop.time_b), max(loop.time_a, loop.time_b),
                            loop.measurement, wire.information_to_covariance(loop.information, dim))


def truth_message(types: Any, sample: robot_sim.Sample, map_frame: str = "map") -> Any:
    """Ground truth of one sample: nav_msgs/Odometry of base_link in the map frame."""
    return pose_message(types, map_frame, BASE_FRAME, sample.stamp, sample.truth)


def drive(sim: robot_sim.RobotSim, publish: Callable[[str, Any], None], types: Any, speedup: float,
          stop: Optional[Callable[[], bool]] = None) -> int:
    """Publish the world's timeline through ``publish(topic, msg)`` at ``speedup`` x real time
    (0 = as fast as possible); the number of messages. ``stop()`` true ends it early."""
    start = time.monotonic()
    sent = 0
    for t, kind, item in robot_sim.timeline(sim):
        if speedup > 0:
            wait = start + (t - sim.t0) / speedup - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        if stop is not None and stop():
            break
        if kind == "odom":
            publish("odom", odom_message(types, item))
            publish("ground_truth", truth_message(types, item))
        else:
            publish("loop_closures", loop_message(types, item, sim.world.dim))
        sent += 1
    return sent


def main(argv: Optional[List[str]] = None) -> int:
    """Console script (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="simulate_robot", description=__doc__.split("\n\n")[0])
    ap.add_argument("--world", default="synthetic_grid", choices=synthetic.SYNTHETIC_NAMES)
    ap.add_argument("--poses", type=int, default=300, help="poses of the grid world (1 m, 1 step a pose)")
    ap.add_argument("--step", type=float, default=1.0, help="s between two poses of the world")
    ap.add_argument("--rate", type=float, default=20.0, help="odom messages per second (simulated)")
    ap.add_argument("--speedup", type=float, default=1.0, help="times faster than real time (0 = as fast as possible)")
    ap.add_argument("--false-rate", type=float, default=0.0, help="false loop closures per true one")
    ap.add_argument("--policy", default="random", choices=["random", "local", "group", "localgroup"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--wait", type=float, default=10.0, help="s to wait for a subscriber before starting")
    args = ap.parse_args(argv)
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from nav_msgs.msg import Odometry

    from msg_adapters.types import rclpy_types

    world = make_world(args.world, args.poses, args.false_rate, args.policy, args.seed)
    sim = robot_sim.RobotSim(world, step=args.step, rate=args.rate)
    rclpy.init()
    node = rclpy.create_node("simulate_robot")
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    pubs = {name: node.create_publisher(Odometry, name, qos) for name in ("odom", "loop_closures", "ground_truth")}
    try:
        deadline = time.monotonic() + args.wait
        while pubs["odom"].get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        print(f"simulate_robot: {robot_sim.summary(sim)}", flush=True)
        sent = drive(sim, lambda topic, msg: pubs[topic].publish(msg), rclpy_types(), args.speedup)
        time.sleep(0.5)  # let reliable writers deliver the last samples
        print(f"simulate_robot: {sent} messages sent", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
