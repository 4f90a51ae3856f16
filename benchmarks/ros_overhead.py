"""What ROS adds per pair: a current image published to `rtd-edge ros` until its change_mask arrives,
minus the node's own detect time (change_regions' timings), median over the runs.

Run it in a loopback-only network namespace (DDS discovery would otherwise reach the network):

    unshare -n -m --propagation private sh -c 'ip link set lo up && ip link set lo multicast on &&
        mount -t tmpfs tmpfs /dev/shm && exec .venv/bin/python -m rtd_edge.benchmarks.ros_overhead --model small'

Prints the CPU, the round trip, detect and the difference (ms, p50 and p90), one row per image size.
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import threading
import time

import cv2


def main() -> None:
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header, String

    from rtd_edge.contract import reference_pair
    from rtd_edge.runtime.cpu import cpu_features, cpu_model
    from rtd_edge.runtime.ros_node import GOAL_QOS, image_msg, spinning

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="small")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=30)
    args = parser.parse_args()

    goal, current = (cv2.imread(str(p), cv2.IMREAD_COLOR) for p in reference_pair())
    rclpy.init()
    node = Node("rtd_edge_bench")
    arrived = threading.Event()
    answers: list[dict] = []
    node.create_subscription(Image, "change_mask", lambda m: arrived.set(), 10)
    node.create_subscription(String, "change_regions", lambda m: answers.append(json.loads(m.data)), 10)
    goal_pub = node.create_publisher(Image, "goal_image", GOAL_QOS)
    current_pub = node.create_publisher(Image, "current_image", 10)
    with spinning(node):
        rtd = subprocess.Popen([sys.executable, "-m", "rtd_edge", "ros", "--model", args.model, "--threads",
                                str(args.threads)], stderr=subprocess.DEVNULL)
        try:
            while current_pub.get_subscription_count() == 0 or node.count_publishers("change_mask") == 0:
                time.sleep(0.05)
            print(f"CPU: {cpu_model()}; features: {' '.join(cpu_features())}; model {args.model}, "
                  f"threads {args.threads}, {args.runs} runs")
            print("| image | round trip p50 | detect p50 | ROS adds p50 | ROS adds p90 |")
            print("|---|---|---|---|---|")
            for side in (256, 640, 1280):
                header = Header()
                goal_pub.publish(image_msg(cv2.resize(goal, (side, side * 3 // 4)), "bgr8", header))
                time.sleep(1.0)   # encoded before the timed currents
                frame = image_msg(cv2.resize(current, (side, side * 3 // 4)), "bgr8", header)
                trips, detects = [], []
                for run in range(args.runs + 3):
                    arrived.clear()
                    before = len(answers)
                    start = time.perf_counter()
                    current_pub.publish(frame)
                    if not arrived.wait(30):
                        raise SystemExit("no change_mask within 30 s")
                    trip = (time.perf_counter() - start) * 1e3
                    while len(answers) == before:
                        time.sleep(0.001)
                    if run >= 3:   # warm-up
                        trips.append(trip)
                        detects.append(sum(answers[-1]["timings_ms"].values()))
                added = sorted(t - d for t, d in zip(trips, detects))
                print(f"| {side}x{side * 3 // 4} | {statistics.median(trips):.1f} | {statistics.median(detects):.1f} | "
                      f"{statistics.median(added):.1f} | {added[int(0.9 * (len(added) - 1))]:.1f} |")
        finally:
            rtd.send_signal(signal.SIGINT)
            rtd.wait(timeout=60)

    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
