"""Send `rtd-edge ros` a goal and a current image and print what it answers: the ROS 2 quick start's
second terminal (README.md), and a start for a robot's own node. ROS 2's wheels have no ros2 CLI.

    rtd-edge ros --model small                   # terminal 1
    python examples/ros_publish_pair.py          # terminal 2: one line per answer, then exit 0

It publishes the goal once on goal_image, then the current image on current_image each --period seconds
until --answers answers came on change_regions; fewer within --timeout seconds: one line, exit 1.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image
from std_msgs.msg import String

HERE = Path(__file__).resolve().parent
# The node's goal_image QoS: reliable and transient-local, so the goal reaches a node started after it
# was published (a publisher must offer at least what the subscription asks, or they never match).
GOAL_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# current_image is subscribed as camera drivers publish: best effort. A lost frame is not resent, so the
# current image is sent again until answered.
CURRENT_QOS = qos_profile_sensor_data


def bgr8(image: np.ndarray, node: Node, frame_id: str) -> Image:
    """An OpenCV image (BGR uint8) as sensor_msgs/Image, by hand: no cv_bridge in the wheels."""
    msg = Image(height=image.shape[0], width=image.shape[1], encoding="bgr8", is_bigendian=0,
                step=image.strides[0], data=image.tobytes())
    msg.header.frame_id = frame_id   # the node copies the current's header onto change_mask
    msg.header.stamp = node.get_clock().now().to_msg()
    return msg


def read(path: str) -> np.ndarray:
    image = cv2.imread(path, cv2.IMREAD_COLOR) if Path(path).is_file() else None
    if image is None:
        sys.exit(f"ros_publish_pair.py: error: cannot read image {path}")
    return image


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--goal", default=str(HERE / "room_goal.png"), help="default: examples/room_goal.png")
    parser.add_argument("--current", default=str(HERE / "room_cur.png"), help="default: examples/room_cur.png")
    parser.add_argument("--answers", type=int, default=3, help="exit after this many answers (default 3)")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for them (default 60)")
    parser.add_argument("--period", type=float, default=1.0, help="seconds between current images (default 1)")
    args = parser.parse_args()
    goal, current = read(args.goal), read(args.current)

    rclpy.init()
    node = Node("rtd_edge_example")
    answers = []
    node.create_subscription(String, "change_regions", lambda msg: answers.append(json.loads(msg.data)), 10)
    goal_pub = node.create_publisher(Image, "goal_image", GOAL_QOS)
    current_pub = node.create_publisher(Image, "current_image", CURRENT_QOS)
    # Once: transient-local keeps it for the node, whenever it starts. A current image that arrives before
    # the goal is dropped (the node has nothing to compare it with); the next one is answered.
    goal_pub.publish(bgr8(goal, node, "goal"))

    deadline, sent, printed = time.monotonic() + args.timeout, 0.0, 0
    try:
        while printed < args.answers:
            if time.monotonic() > deadline:
                print(f"ros_publish_pair.py: error: {printed} of {args.answers} answers on change_regions within "
                      f"{args.timeout:g} s: is `rtd-edge ros` running, with the same ROS_DOMAIN_ID and "
                      "ROS_AUTOMATIC_DISCOVERY_RANGE?", file=sys.stderr)
                return 1
            if time.monotonic() - sent >= args.period:
                current_pub.publish(bgr8(current, node, "camera"))
                sent = time.monotonic()
            rclpy.spin_once(node, timeout_sec=0.05)   # runs the change_regions callback
            for report in answers[printed:args.answers]:
                printed += 1
                detector_ms = sum(report.get("timings_ms", {}).values())   # the node's own time, not transport
                took = f", {detector_ms:.0f} ms in the detector" if detector_ms else ""
                regions = len(report["regions"])
                print(f"answer {printed}: {regions} region{'s' * (regions != 1)}, {report['changed_fraction']:.1%} "
                      f"changed{took} (goal {report.get('goal_name', '?')!r})", flush=True)
    except (KeyboardInterrupt, ExternalShutdownException):   # Ctrl-C
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
