"""What ROS adds per pair: a current image published to `rtd-edge ros` until its change_mask arrives,
minus the node's own detect time (change_regions' timings), median over the runs; raw (bgr8) and
compressed (JPEG at OpenCV's quality 95, compressed_image_transport's default, encoded before the clock
starts, as the camera's side does it: the node's decoding is in what ROS adds).

Run it in a loopback-only network namespace (DDS discovery would otherwise reach the network):

    unshare -n -m --propagation private sh -c 'ip link set lo up && ip link set lo multicast on &&
        mount -t tmpfs tmpfs /dev/shm && exec .venv/bin/python -m rtd_edge.benchmarks.ros_overhead --model small'

Prints the CPU, the round trip, detect and the difference (ms, p50 and p90), one row per image size,
transport and current_image QoS (the sensor-data default, best effort; reliable by qos_overrides), with
the images lost on the way.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import statistics
import subprocess
import sys
import threading
import time

import cv2

SIDES = (256, 640, 1280)   # 4:3 images: 256x192, 640x480, 1280x960
WARM_UP = 3
# The node's current_image subscription: the sensor-data default, and reliable by its qos_overrides parameter
# (the publisher here is reliable, so the subscription decides how each image travels).
QOS = ("best_effort", "reliable")
LOST_AFTER_S = 5.0   # a current image unanswered this long was lost on the way (best effort does not resend)


def row(image: str, transport: str, reliability: str, lost: int, runs: int, trips: list, detects: list) -> str:
    qos = "best effort (default)" if reliability == "best_effort" else "reliable (override)"
    if not trips:
        return f"| {image} | {transport} | {qos} | {lost} of {runs + WARM_UP} | - | - | - | - |"
    added = sorted(t - d for t, d in zip(trips, detects))
    return (f"| {image} | {transport} | {qos} | {lost} of {runs + WARM_UP} | {statistics.median(trips):.1f} | "
            f"{statistics.median(detects):.1f} | {statistics.median(added):.1f} | "
            f"{added[int(0.9 * (len(added) - 1))]:.1f} |")


def main() -> None:
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import CompressedImage, Image
    from std_msgs.msg import String

    from rtd_edge.model.contract import reference_pair
    from rtd_edge.runtime.cpu import cpu_features, cpu_model
    from rtd_edge.runtime.ros_node import GOAL_QOS, spinning

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="small")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=30)
    args = parser.parse_args()

    pair = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in reference_pair()]
    rclpy.init()
    node = Node("rtd_edge_bench")
    arrived = threading.Event()
    answers: list[dict] = []
    node.create_subscription(Image, "change_mask", lambda m: arrived.set(), 10)
    node.create_subscription(String, "change_regions", lambda m: answers.append(json.loads(m.data)), 10)
    publishers = {transport: (node.create_publisher(kind, f"goal_image{suffix}", GOAL_QOS),
                              node.create_publisher(kind, f"current_image{suffix}", 10))
                  for transport, kind, suffix in (("raw", Image, ""), ("compressed", CompressedImage, "/compressed"))}
    with spinning(node):
        print(f"CPU: {cpu_model()}; features: {' '.join(cpu_features())}; model {args.model}, "
              f"threads {args.threads}, {args.runs} runs")
        print("| image | transport | current_image QoS | lost | round trip p50 | detect p50 | ROS adds p50 | "
              "ROS adds p90 |")
        print("|---|---|---|---|---|---|---|---|")
        for transport, (goal_pub, current_pub) in publishers.items():
            for reliability in QOS:
                with rtd_node(args, transport, reliability, node, current_pub):
                    for side in SIDES:
                        goal, current = (message(cv2.resize(image, (side, side * 3 // 4)), transport)
                                         for image in pair)
                        goal_pub.publish(goal)
                        time.sleep(1.0)   # encoded before the timed currents
                        trips, detects, lost = round_trips(current_pub, current, arrived, answers, args.runs)
                        print(row(f"{side}x{side * 3 // 4}", transport, reliability, lost, args.runs, trips, detects))
    node.destroy_node()
    rclpy.shutdown()


def message(image, transport: str):
    """``image`` as the message ``transport`` carries: bgr8, or a JPEG (encoded here, off the clock)."""
    from sensor_msgs.msg import CompressedImage
    from std_msgs.msg import Header

    from rtd_edge.runtime.ros_node import image_msg

    if transport == "raw":
        return image_msg(image, "bgr8", Header())
    return CompressedImage(format="jpeg", data=cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())


@contextlib.contextmanager
def rtd_node(args, transport: str, reliability: str, node, current_pub):
    """`rtd-edge ros` with ``image_transport`` ``transport`` and its current image subscription's
    ``reliability`` for the block, once it is subscribed and its change_mask seen (an answer sent before
    would be lost); stopped after it."""
    topic = "/current_image" + ("" if transport == "raw" else f"/{transport}")
    rtd = subprocess.Popen([sys.executable, "-m", "rtd_edge", "ros", "--model", args.model, "--threads",
                            str(args.threads), "--ros-args", "-p", f"image_transport:={transport}", "-p",
                            f"qos_overrides.{topic}.subscription.reliability:={reliability}"],
                           stderr=subprocess.DEVNULL)
    try:
        while current_pub.get_subscription_count() == 0 or node.count_publishers("change_mask") == 0:
            if rtd.poll() is not None:
                raise SystemExit(f"rtd-edge ros ended (exit code {rtd.returncode}) before subscribing")
            time.sleep(0.05)
        yield
    finally:
        rtd.send_signal(signal.SIGINT)
        rtd.wait(timeout=60)


def round_trips(current_pub, frame, arrived: threading.Event, answers: list, runs: int):
    """Each answered run's round trip and the node's detect time (ms), after the warm-up runs, and how many
    runs went unanswered (lost)."""
    trips, detects, lost = [], [], 0
    for run in range(runs + WARM_UP):
        arrived.clear()
        before = len(answers)
        start = time.perf_counter()
        current_pub.publish(frame)
        if not arrived.wait(LOST_AFTER_S):
            lost += 1
            continue
        trip = (time.perf_counter() - start) * 1e3
        while len(answers) == before:
            time.sleep(0.001)
        if run >= WARM_UP:
            trips.append(trip)
            detects.append(sum(answers[-1]["timings_ms"].values()))
    return trips, detects, lost


if __name__ == "__main__":
    main()
