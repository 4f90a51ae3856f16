"""One run of `rtd-edge ros` on a real ROS 2 graph; test_ros.py starts it inside a loopback-only
network namespace and checks what it prints (JSON on the last line of stdout).

    python tests/ros_scenario.py GOAL CUR -- NODE_ARGS...
    python tests/ros_scenario.py --start -- NODE_ARGS...
    python tests/ros_scenario.py --compressed GOAL.png CUR.png CUR.jpg -- NODE_ARGS...
    python tests/ros_scenario.py --goals FOLDER GOAL CUR -- NODE_ARGS...

It publishes the goal before the node starts (transient-local must deliver it), starts the node,
sends bad messages between good current images, collects change_mask and change_regions, sets
parameters at run time and sends one more current image, then a goal the node must refuse, a current
image (which must go unanswered), a new goal and a current image, then stops the node with Ctrl-C's SIGINT.
With --start it only starts the node and stops it so once it is ready
(saying how its current_image subscription's QoS came out), or reports how it ended before. With
--compressed it publishes the files' own bytes as CompressedImage: the PNG goal, then from a best-effort
publisher (a camera driver's QoS) the JPEG current, the JPEG cut in half, and the PNG current. With
--goals it starts the node with goals kept in FOLDER under the name "shelf" and no goal message at all:
a current image (unanswered), a capture_goal nothing answers, GOAL captured as "shelf", CUR; goal_name
set to "table", GOAL mirrored captured, CUR; goal_name back to "shelf", CUR; bad names; then it restarts the node
and sends CUR, which the goal kept as "shelf" answers. /diagnostics is read throughout.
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
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import String
from std_srvs.srv import Trigger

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


class Listener:
    """The test's node for --goals: change_mask, change_regions and /diagnostics collected, current images
    published, capture_goal called, parameters set."""

    def __init__(self):
        self.node = Node("rtd_edge_test")
        self.masks, self.regions, self.diagnostics = [], [], []
        self.node.create_subscription(Image, "change_mask", self.masks.append, 10)
        self.node.create_subscription(String, "change_regions", lambda m: self.regions.append(json.loads(m.data)), 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._diagnostics, 10)
        self.current_pub = self.node.create_publisher(Image, "current_image", 10)
        self.capture = self.node.create_client(Trigger, "capture_goal")

    def _diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name == "rtd_edge: detector":
                self.diagnostics.append({"level": int.from_bytes(status.level, "little"), "message": status.message,
                                         "hardware_id": status.hardware_id,
                                         "values": {kv.key: kv.value for kv in status.values}})

    def ready(self) -> None:
        """The node's subscription, publishers and service are seen (a fresh node: after a restart too)."""
        wait_for(lambda: self.current_pub.get_subscription_count() > 0, 60, "the node's current_image subscription")
        wait_for(lambda: self.node.count_publishers("change_regions") > 0, 60, "the node's change_regions")
        wait_for(self.capture.service_is_ready, 60, "the capture_goal service")

    def settled(self) -> int:
        """The number of answers, once no more are coming (those to frames sent while a capture waited)."""
        seen = -1
        while seen != len(self.masks) or len(self.masks) != len(self.regions):
            seen = len(self.masks)
            time.sleep(0.7)
        return seen

    def answer(self, image: np.ndarray, frame_id: str, resend: float | None = None) -> dict:
        """Publish ``image`` (again each ``resend`` seconds, until answered) and return its answer: the mask
        and the regions JSON."""
        before = self.settled()
        msg = image_msg(image, "bgr8")
        msg.header.frame_id = frame_id
        deadline = time.monotonic() + 60

        def answered():
            return len(self.masks) > before and len(self.regions) > before

        while not answered():
            if time.monotonic() > deadline:
                raise SystemExit(f"timed out waiting for the answer to {frame_id}")
            self.current_pub.publish(msg)
            if resend is None:
                wait_for(answered, 60, f"the answer to {frame_id}")
            else:
                time.sleep(resend)
        mask = self.masks[before]
        return {"frame_id": mask.header.frame_id, "goal_name": self.regions[before]["goal_name"],
                "goal": self.regions[before]["goal"],
                "mask": np.frombuffer(bytes(mask.data), np.uint8).reshape(mask.height, mask.width).tolist()}

    def capture_goal(self, image: np.ndarray | None, frame_id: str = "") -> list:
        """Call capture_goal, publishing ``image`` every 0.2 s until it answers (the call must reach the node
        first: the frames before it are answered, not taken); [success, message]."""
        future = self.capture.call_async(Trigger.Request())
        msg = None if image is None else image_msg(image, "bgr8")
        if msg is not None:
            msg.header.frame_id = frame_id
        deadline = time.monotonic() + 60
        while not future.done():
            if time.monotonic() > deadline:
                raise SystemExit("timed out waiting for capture_goal's answer")
            if msg is not None:
                self.current_pub.publish(msg)
            time.sleep(0.2)
        return [future.result().success, future.result().message]

    def diagnosed(self, condition, what: str, sending: Image | None = None) -> dict:
        """The first /diagnostics status from now on that meets ``condition``, ``sending`` a current image each
        0.5 s meanwhile (best effort: the first may be lost while the node's end has not matched ours)."""
        start, deadline = len(self.diagnostics), time.monotonic() + 30
        while not any(condition(d) for d in self.diagnostics[start:]):
            if time.monotonic() > deadline:
                raise SystemExit(f"timed out waiting for {what}")
            if sending is not None:
                self.current_pub.publish(sending)
            time.sleep(0.5)
        return next(d for d in self.diagnostics[start:] if condition(d))


def goals(folder: str, goal_path: str, current_path: str, node_args: list[str]) -> None:
    goal, current = cv2.imread(goal_path, cv2.IMREAD_COLOR), cv2.imread(current_path, cv2.IMREAD_COLOR)
    node_args = ["--goals-folder", folder, "--goal-name", "shelf", *node_args]
    rclpy.init()
    listener = Listener()
    report = {}
    with spinning(listener.node):
        with node_process(node_args) as rtd:
            listener.ready()
            report["first"] = first_run(listener, goal, current)
            rtd.send_signal(signal.SIGINT)
            report["log"], report["exit_code"] = rtd.communicate(timeout=60)[1], rtd.returncode
        with node_process(node_args) as rtd:   # the same folder and name, no goal message: the goal kept
            listener.ready()
            report["restarted"] = listener.answer(current, "after_restart", resend=1.0)
            rtd.send_signal(signal.SIGINT)
            report["restart_log"], report["restart_exit_code"] = rtd.communicate(timeout=60)[1], rtd.returncode
    listener.node.destroy_node()
    rclpy.shutdown()
    print(json.dumps(report))


def first_run(listener: Listener, goal: np.ndarray, current: np.ndarray) -> dict:
    node, out = listener.node, {}
    out["no_goal_diagnostics"] = listener.diagnosed(lambda d: d["values"]["frames_dropped"] != "0",
                                                    "diagnostics counting an unanswered frame",
                                                    sending=image_msg(current, "bgr8"))   # no goal kept yet
    out["set_timeout"] = set_parameters(node, [("capture_timeout", 0.5)])
    out["capture_none"] = listener.capture_goal(None)           # no current image comes: refused in 0.5 s
    out["set_timeout"] += set_parameters(node, [("capture_timeout", 30.0)])
    out["capture_shelf"] = listener.capture_goal(goal, "capture_shelf")
    out["shelf"] = listener.answer(current, "current_shelf")
    out["set_table"] = set_parameters(node, [("goal_name", "table")])
    out["capture_table"] = listener.capture_goal(cv2.flip(goal, 1), "capture_table")   # GOAL mirrored
    out["table"] = listener.answer(current, "current_table")
    out["set_shelf"] = set_parameters(node, [("goal_name", "shelf")])
    out["shelf_again"] = listener.answer(current, "current_shelf_again")
    out["set_bad"] = set_parameters(node, [("goal_name", "../shelf"), ("goal_name", "a b"), ("goal_name", "x" * 65),
                                           ("goal_name", ""), ("goals_folder", "/tmp")])
    answered = listener.settled()
    out["answered"] = answered
    out["diagnostics"] = listener.diagnosed(lambda d: d["values"]["frames_answered"] == str(answered) and
                                            d["level"] == 0, "diagnostics counting every answer, no drop since")
    return out


def main() -> None:
    if sys.argv[1] == "--start":
        return start(sys.argv[3:])
    if sys.argv[1] == "--compressed":
        return compressed(*sys.argv[2:5], sys.argv[6:])
    if sys.argv[1] == "--goals":
        return goals(*sys.argv[2:5], sys.argv[6:])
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
