"""One run of `rtd-edge ros` on a real ROS 2 graph; test_ros.py starts it inside a loopback-only
network namespace and checks what it prints (JSON on the last line of stdout).

    python tests/ros_scenario.py GOAL CUR -- NODE_ARGS...
    python tests/ros_scenario.py --start -- NODE_ARGS...
    python tests/ros_scenario.py --compressed GOAL.png CUR.png CUR.jpg -- NODE_ARGS...

It publishes the goal before the node starts (transient-local must deliver it), starts the node,
sends bad messages between good current images, collects change_mask and change_regions, sets
parameters at run time and sends one more current image, then a goal the node must refuse, a current
image (which must go unanswered), a new goal and a current image, then stops the node with Ctrl-C's SIGINT. With --start it only starts the node and stops it so once it is ready
(saying how its current_image subscription's QoS came out), or reports how it ended before. With
--compressed it publishes the files' own bytes as CompressedImage: the PNG goal, then from a best-effort
publisher (a camera driver's QoS) the JPEG current, the JPEG cut in half, and the PNG current.
"""

import contextlib
import json
import re
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import String

from rtd_edge.runtime.ros_node import GOAL_QOS, spinning


def image_msg(array: np.ndarray, encoding: str, **override) -> Image:
    msg = Image()
    msg.height, msg.width = array.shape[:2]
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = array.strides[0]
    msg.data = array.tobytes()
    for key, value in override.items():
        setattr(msg, key, value)
    return msg


def wait_for(condition, seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out waiting for {what}")
        time.sleep(0.02)


def subscription_qos(node: Node, topic: str) -> list[list[str]]:
    """[reliability, durability] of each of the rtd_edge node's subscriptions to ``topic``, once it is seen."""
    def found():
        return [[info.qos_profile.reliability.name, info.qos_profile.durability.name]
                for info in node.get_subscriptions_info_by_topic(topic) if info.node_name == "rtd_edge"]

    wait_for(found, 60, f"the node's subscription to {topic}")
    return found()


@contextlib.contextmanager
def node_process(node_args: list[str]):
    """`rtd-edge ros NODE_ARGS` as a child process (its stderr piped), killed if the scenario fails before
    stopping it: no node is left running."""
    rtd = subprocess.Popen([sys.executable, "-m", "rtd_edge", "ros", *node_args], stderr=subprocess.PIPE,
                           text=True)
    try:
        yield rtd
    finally:
        if rtd.poll() is None:
            rtd.kill()
            rtd.wait()


def start(node_args: list[str]) -> None:
    """Start the node, stop it with SIGINT once ready. Its current_image QoS is read from its ready line
    (no ROS node of ours: nothing here waits on discovery)."""
    log, qos = [], None
    with node_process(node_args) as rtd:
        for line in rtd.stderr:   # until it says it is ready, or ends
            log.append(line)
            if "ready:" in line:
                qos = re.search(r"/current_image \(([^)]*)\)", line).group(1)
                rtd.send_signal(signal.SIGINT)
                break
        log.append(rtd.communicate(timeout=60)[1])
    print(json.dumps({"log": "".join(log), "exit_code": rtd.returncode, "current_qos": qos}))


def compressed_msg(data: bytes, image_format: str, frame_id: str = "") -> CompressedImage:
    msg = CompressedImage(format=image_format, data=data)
    msg.header.frame_id = frame_id
    return msg


def compressed(goal_path: str, png_path: str, jpeg_path: str, node_args: list[str]) -> None:
    goal, png, jpeg = (open(path, "rb").read() for path in (goal_path, png_path, jpeg_path))
    rclpy.init()
    node = Node("rtd_edge_test")
    masks = {}   # frame_id -> the first change_mask answering it (best effort: a message may be resent)
    node.create_subscription(Image, "change_mask", lambda m: masks.setdefault(m.header.frame_id, m), 10)
    goal_pub = node.create_publisher(CompressedImage, "goal_image/compressed", GOAL_QOS)
    current_pub = node.create_publisher(CompressedImage, "current_image/compressed", qos_profile_sensor_data)

    def until_answered(msg: CompressedImage) -> None:
        """Sent again each second until answered: best effort may lose one before both ends have matched."""
        deadline = time.monotonic() + 60
        while msg.header.frame_id not in masks:
            if time.monotonic() > deadline:
                raise SystemExit(f"timed out waiting for the answer to {msg.header.frame_id}")
            current_pub.publish(msg)
            time.sleep(1.0)

    with spinning(node):
        goal_pub.publish(compressed_msg(goal, "png"))
        with node_process(node_args) as rtd:
            wait_for(lambda: current_pub.get_subscription_count() > 0, 60, "the node's compressed subscription")
            qos = {topic: subscription_qos(node, topic) for topic in ("/goal_image/compressed",
                                                                     "/current_image/compressed")}
            time.sleep(1.0)                                            # the goal arrived and was encoded
            until_answered(compressed_msg(jpeg, "jpeg", "jpeg"))
            current_pub.publish(compressed_msg(jpeg[:len(jpeg) // 2], "jpeg", "cut"))   # cut off in transit
            time.sleep(0.5)
            until_answered(compressed_msg(png, "png", "png"))        # still answering after it
            rtd.send_signal(signal.SIGINT)
            _, log = rtd.communicate(timeout=60)
    node.destroy_node()
    rclpy.shutdown()
    print(json.dumps({
        "masks": {frame_id: np.frombuffer(bytes(m.data), np.uint8).reshape(m.height, m.width).tolist()
                  for frame_id, m in masks.items()},
        "qos": qos, "log": log, "exit_code": rtd.returncode,
    }))


def main() -> None:
    if sys.argv[1] == "--start":
        return start(sys.argv[3:])
    if sys.argv[1] == "--compressed":
        return compressed(*sys.argv[2:5], sys.argv[6:])
    goal_path, current_path, _, *node_args = sys.argv[1:]
    goal, current = cv2.imread(goal_path, cv2.IMREAD_COLOR), cv2.imread(current_path, cv2.IMREAD_COLOR)
    rclpy.init()
    node = Node("rtd_edge_test")
    masks, regions, overlays = [], [], []
    node.create_subscription(Image, "change_mask", masks.append, 10)
    node.create_subscription(String, "change_regions", lambda m: regions.append(json.loads(m.data)), 10)
    node.create_subscription(Image, "change_overlay", overlays.append, 10)
    goal_pub = node.create_publisher(Image, "goal_image", GOAL_QOS)
    current_pub = node.create_publisher(Image, "current_image", 10)
    with spinning(node):
        # The goal as rgb8, before the node exists: transient-local keeps it for the late subscriber.
        first_goal = image_msg(np.ascontiguousarray(goal[:, :, ::-1]), "rgb8")
        first_goal.header.frame_id, first_goal.header.stamp.sec = "room_goal", 42
        goal_pub.publish(first_goal)
        with node_process(node_args) as rtd:
            run_scenario(rtd, node, masks, regions, overlays, goal_pub, current_pub, goal, current)
    node.destroy_node()
    rclpy.shutdown()


def run_scenario(rtd, node, masks, regions, overlays, goal_pub, current_pub, goal, current) -> None:
    wait_for(lambda: current_pub.get_subscription_count() > 0, 60, "the node's current_image subscription")
    wait_for(lambda: node.count_publishers("change_mask") > 0, 60, "the node's change_mask publisher")

    def send(msg: Image, answers: int) -> None:
        msg.header.frame_id = "camera_optical"   # to come back on what answers it
        current_pub.publish(msg)
        wait_for(lambda: len(masks) >= answers, 60, f"answer {answers}")

    bad = [
        image_msg(current, "yuv422"),                                  # an encoding it does not read
        image_msg(current, "bgr8", step=10),                           # step shorter than a row
        image_msg(current, "bgr8", data=current.tobytes()[:-7]),       # data short of step x height
        image_msg(current, "bgr8", height=200_000, width=200_000),     # past the runtime's pixel limit
    ]
    time.sleep(1.0)                                                    # the goal arrived and was encoded
    send(image_msg(current, "bgr8"), 1)
    for msg in bad:
        current_pub.publish(msg)
        time.sleep(0.3)
    send(image_msg(np.ascontiguousarray(current[:, :, ::-1]), "rgb8"), 2)   # still answering after them
    send(image_msg(np.ascontiguousarray(current.astype(np.uint16) * 257), "bgr16"), 3)

    wait_for(lambda: len(regions) >= 3 and len(overlays) >= 3, 60, "the regions and overlays of all three")
    results = set_parameters(node, [("threshold", 0.999), ("min_area", 1_000_000), ("overlay", False),
                                    ("model", "/etc/passwd"), ("threads", -1), ("threshold", 2.0)])
    send(image_msg(current, "bgr8"), 4)
    wait_for(lambda: len(regions) >= 4, 60, "the regions after the parameters were set")
    time.sleep(0.5)   # an overlay, had one been sent, would have come with them
    after = {"set": results, "regions": regions[3], "overlays": len(overlays) - 3,
             "mask_changed": int(np.count_nonzero(np.frombuffer(bytes(masks[3].data), np.uint8)))}
    after["new_goal"] = replace_goal(goal_pub, current_pub, masks, regions, goal, current)
    masks, regions, overlays = masks[:3], regions[:3], overlays[:3]
    rtd.send_signal(signal.SIGINT)
    _, log = rtd.communicate(timeout=60)
    first = masks[0]
    print(json.dumps({
        "after_set": after,
        "masks": [{"encoding": m.encoding, "shape": [m.height, m.width], "frame_id": m.header.frame_id,
                   "same_as_first": bytes(m.data) == bytes(first.data)} for m in masks],
        "first_mask": np.frombuffer(bytes(first.data), np.uint8).reshape(first.height, first.width).tolist(),
        "regions": regions,
        "overlays": [{"encoding": m.encoding, "shape": [m.height, m.width],
                      "frame_id": m.header.frame_id} for m in overlays],
        "log": log,
        "exit_code": rtd.returncode,
    }))


def replace_goal(goal_pub, current_pub, masks, regions, goal, current) -> dict:
    """A goal the node refuses (an encoding it does not read), a current image, then a good goal and a
    current image: what answered each of the two currents (4 answers before)."""
    goal_pub.publish(image_msg(goal, "8UC3"))
    time.sleep(1.0)                                                    # the goal arrived and was refused
    current_pub.publish(image_msg(current, "bgr8"))
    time.sleep(2.0)                                                    # an answer would have come by now
    after_refused = len(masks) - 4
    second = image_msg(goal, "bgr8")
    second.header.frame_id, second.header.stamp.sec, second.header.stamp.nanosec = "room_goal_2", 43, 7
    goal_pub.publish(second)
    time.sleep(1.0)                                                    # the goal arrived and was encoded
    current_pub.publish(image_msg(current, "bgr8"))
    wait_for(lambda: len(regions) >= 5, 60, "the answer against the new goal")
    return {"answers_after_refused": after_refused, "goal": regions[4]["goal"]}


def set_parameters(node, values: list[tuple[str, object]]) -> list[list]:
    """[successful, reason] of setting each (name, value) on the rtd_edge node, one at a time."""
    client = AsyncParameterClient(node, "rtd_edge")
    wait_for(lambda: client.services_are_ready(), 60, "the node's parameter services")
    results = []
    for name, value in values:
        future = client.set_parameters([Parameter(name, value=value)])
        wait_for(future.done, 60, f"setting {name}")
        result = future.result().results[0]
        results.append([result.successful, result.reason])
    return results


if __name__ == "__main__":
    main()
