"""``rtd-edge ros``: the detector as a ROS 2 node (extra ``[ros]``), where a robot's software lives.

Topics (relative names, so they remap the ROS way: ``--ros-args -r goal_image:=/camera/goal``):

    goal_image      sensor_msgs/Image in; transient-local, so a goal published before the node
                    started still arrives; each new goal is encoded once (goal caching)
    current_image   sensor_msgs/Image in, with the sensor-data QoS of camera drivers (best effort: a
                    reliable subscription would not match them); each is compared with the latest goal
    change_mask     sensor_msgs/Image out, mono8 0/255 at the current image's size, its header
    change_regions  std_msgs/String out, the JSON that ``rtd-edge infer --json`` writes, plus "goal":
                    the header (stamp, frame_id) of the goal image it was compared with, and
                    "number", that goal's count among the goals the node has read (1, 2, ...), and
                    "goal_name", the name it was taken under
    change_overlay  sensor_msgs/Image out, bgr8 (with ``overlay``)
    /diagnostics    diagnostic_msgs/DiagnosticArray out at 1 Hz: "rtd_edge: detector", hardware_id the
                    model; WARN without a goal or after frames dropped in the last second; backend, model,
                    model_file, goal_name, latency_p50_ms (arrival to answer, the last 100), frames_answered,
                    frames_dropped (replaced while waiting, refused, or without a goal), align

Service: ``capture_goal`` (std_srvs/Trigger): the next current image becomes the goal (encoded once),
named goal_name; the response says so once it is taken, or why not (none within ``capture_timeout``
seconds, default 5, or refused: the goal before stays).

Goals by name: with ``goals_folder`` each goal (captured or a goal_image message) is kept as
``<goals_folder>/<goal_name>.png`` (lossless, written atomically); setting ``goal_name`` while the node
runs switches to the goal kept under that name, and at start the one kept under ``goal_name`` is the
goal, so a restart keeps the goals. A name with no goal kept leaves the node without one (current images
unanswered) until one is captured or published under it: another viewpoint's goal would mark the room
changed. Names are 1 to 64 letters, digits, ``_`` or ``-``.

With ``image_transport:=compressed`` both inputs are sensor_msgs/CompressedImage (JPEG or PNG) on
image_transport's names, ``goal_image/compressed`` and ``current_image/compressed`` (after remapping the
base name, as image_transport does), decoded as ``infer`` decodes a file. Each subscription's history,
depth, reliability and durability can be overridden by rclpy's ``qos_overrides`` parameters
(``-p qos_overrides./current_image.subscription.reliability:=reliable``).

With the ``align`` parameter each current image is registered to the goal first (runtime/align.py);
its pixels the goal does not see are never marked changed, and change_regions says how it went.

Images are converted from bgr8, rgb8, bgra8, rgba8, mono8, mono16 and the 16-bit colour
encodings; a message that cannot be an image (unknown encoding, ``step`` or ``data`` that do not
fit its size, past the runtime's limits) is logged in one line and dropped. A refused goal image
leaves the node without a goal, not with the one before (which the robot has replaced; a mask
cannot carry a warning): current images are dropped, with a log line every 10 s, until a goal
image is read. Detection runs on a
worker thread of its own: the executor never waits on it, and a current image that arrives while
one is being processed replaces the waiting one instead of queueing without bound.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import re
import statistics
import threading
import time
from collections import deque
from dataclasses import dataclass, fields, replace
from pathlib import Path

import cv2
import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSPolicyKind, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import String
from std_srvs.srv import Trigger

from rtd_edge.errors import InputError, RTDError, first_line
from rtd_edge.model.files import model_label
from rtd_edge.files.outputs import check_output_folder, make_output_folder, save_image
from rtd_edge.runtime.detector import check_min_area, check_min_difference, check_threads, check_threshold
from rtd_edge.runtime.regions import MIN_DIFFERENCE, SMALLEST_TARGET_PX
from rtd_edge.runtime.images import MAX_PIXELS, decode_image, load_image
from rtd_edge.runtime.outputs import render_overlay, run_report

# encoding -> (channels, dtype, the OpenCV channel order it converts to by reversing: True for RGB(A))
ENCODINGS = {
    "bgr8": (3, np.uint8, False), "rgb8": (3, np.uint8, True), "bgra8": (4, np.uint8, False),
    "rgba8": (4, np.uint8, True), "mono8": (1, np.uint8, False), "mono16": (1, np.uint16, False),
    "bgr16": (3, np.uint16, False), "rgb16": (3, np.uint16, True), "bgra16": (4, np.uint16, False),
    "rgba16": (4, np.uint16, True),
}
NODE_NAME = "rtd_edge"
# goal_image's: a goal published before a subscriber started still reaches it (publishers must match).
GOAL_QOS = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
# current_image's: what camera drivers publish with (best effort, volatile, keep last 5); a reliable
# subscription would not match them, and a stale frame is not worth resending.
CURRENT_QOS = qos_profile_sensor_data
# What the qos_overrides parameters may change on the two subscriptions (rclpy's defaults, and durability,
# which decides whether a goal published before the node started still arrives).
QOS_OVERRIDES = QoSOverridingOptions([QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH, QoSPolicyKind.RELIABILITY,
                                      QoSPolicyKind.DURABILITY])
# image_transport parameter -> the message its inputs are; compressed topics are "<base>/compressed".
TRANSPORTS = {"raw": Image, "compressed": CompressedImage}
# A goal's name is its file's name in goals_folder: no path separators, dots or spaces, nothing to escape.
GOAL_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
LATENCIES = 100              # the answers latency_p50_ms is the median of (the last ones)
DIAGNOSTICS_PERIOD_S = 1.0   # /diagnostics at 1 Hz, as diagnostic_updater publishes


def image_from_msg(msg: Image, name: str) -> np.ndarray:
    """A sensor_msgs/Image as an OpenCV-layout array (grey, BGR or BGRA; 8- or 16-bit), checked."""
    if msg.encoding not in ENCODINGS:
        raise InputError(f"{name}: encoding {msg.encoding!r} is not supported (one of {', '.join(ENCODINGS)})")
    channels, dtype, reversed_order = ENCODINGS[msg.encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height < 1 or width < 1:
        raise InputError(f"{name}: empty image ({width}x{height})")
    if width * height > MAX_PIXELS:
        raise InputError(f"{name}: image is {width}x{height} pixels, more than the limit of "
                         f"{MAX_PIXELS / 1e6:g} megapixels")
    row = width * channels * np.dtype(dtype).itemsize
    if step < row:
        raise InputError(f"{name}: step {step} is shorter than a row of {width} {msg.encoding} pixels ({row} bytes)")
    if len(msg.data) != step * height:
        raise InputError(f"{name}: {len(msg.data)} bytes of data, expected step x height = {step * height}")
    rows = np.frombuffer(msg.data, np.uint8).reshape(height, step)[:, :row]   # a view of the message
    if np.dtype(dtype).itemsize == 1:
        image = rows.reshape(height, width, channels)
    else:   # 16-bit: to this machine's byte order
        wire = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
        image = np.ascontiguousarray(rows).view(wire).astype(dtype).reshape(height, width, channels)
    if channels == 1:
        return image[:, :, 0]
    if reversed_order:   # RGB(A) to OpenCV's BGR(A): cvtColor, not a reversed (strided) copy
        return cv2.cvtColor(image, cv2.COLOR_RGB2BGR if channels == 3 else cv2.COLOR_RGBA2BGRA)
    return image


def image_of(msg: Image | CompressedImage, name: str) -> np.ndarray:
    """A message's image as BGR uint8: a CompressedImage's bytes through the decoder, header checks and
    limits of an image file (infer's refusals), an Image's pixels through ``image_from_msg``."""
    if isinstance(msg, CompressedImage):
        return load_image(decode_image(bytes(msg.data), name), name)
    return load_image(image_from_msg(msg, name), name)


def image_msg(array: np.ndarray, encoding: str, header) -> Image:
    """A mono8 or bgr8 uint8 array as a sensor_msgs/Image with ``header``."""
    msg = Image()
    msg.header = header
    msg.height, msg.width = array.shape[:2]
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = array.shape[1] * (array.shape[2] if array.ndim == 3 else 1)
    msg.data = np.ascontiguousarray(array).tobytes()
    return msg


@dataclass
class Settings:
    """The node's settings: the CLI's options, overridable as ROS parameters (``-p threshold:=0.4``)."""

    model: str = ""            # "" : the default bundled model
    backend: str = "auto"
    precision: str = "auto"
    threads: int = 0           # 0: the backend's choice
    threshold: float = -1.0    # below 0: argmax
    min_area: int = SMALLEST_TARGET_PX   # as infer's --min-area
    min_difference: float = MIN_DIFFERENCE   # as infer's --min-difference
    overlay: bool = False
    align: bool = False        # register each current image to the goal before detecting (infer --align)
    image_transport: str = "raw"   # a ROS parameter only: "compressed" subscribes <base>/compressed
    goals_folder: str = ""     # where goals are kept as NAME.png ("" : in memory only, none kept)
    goal_name: str = "goal"   # the goal compared (and the name a new one is kept under)
    capture_timeout: float = 5.0   # a ROS parameter only: seconds capture_goal waits for a current image


_KINDS = {str: "a string", int: "a whole number", float: "a number", bool: "true or false"}
# What a parameter set while the node runs may change: it applies from the next current image. The others
# choose the model and what runs it, opened once at start.
LIVE = ("threshold", "min_area", "min_difference", "overlay", "goal_name", "capture_timeout")


def setting(name: str, value, default):
    """The ROS parameter ``name``'s ``value`` as the setting takes it (of ``default``'s type; a whole number for
    a number), checked as the CLI checks the option: InputError naming the parameter otherwise."""
    kind = type(default)
    if kind is float and type(value) is int:
        value = float(value)
    if type(value) is not kind:
        raise InputError(f"parameter {name} must be {_KINDS[kind]}, got {value!r}")
    if name == "threshold":
        check_threshold(None if value < 0 else value)   # below 0: argmax (NaN is not below 0: refused)
    elif name == "min_area":
        check_min_area(value)
    elif name == "min_difference":
        check_min_difference(value)
    elif name == "threads":
        check_threads(value or None)
    elif name == "image_transport" and value not in TRANSPORTS:
        raise InputError(f"parameter image_transport must be {' or '.join(TRANSPORTS)}, got {value!r}")
    elif name == "goal_name" and not GOAL_NAME.fullmatch(value):
        raise InputError(f"parameter goal_name must be 1 to 64 letters, digits, _ or -, got {value!r}")
    elif name == "goals_folder" and value:
        try:
            check_output_folder(value)
        except InputError as err:
            raise InputError(f"parameter goals_folder: {err}") from None
    elif name == "capture_timeout" and not (0 < value < math.inf):
        raise InputError(f"parameter capture_timeout must be a number of seconds above 0, got {value!r}")
    return value


class LatestOnly:
    """A one-item slot per kind: a new item replaces the one still waiting (no unbounded queue)."""

    def __init__(self):
        self._waiting: dict[str, object] = {}   # in the order put: what changes the goal, in the robot's order
        self._changed = threading.Condition()
        self.closed = False

    def put(self, kind: str, item) -> bool:
        """Whether an item of ``kind`` was waiting (and is replaced: never taken)."""
        with self._changed:
            replaced = self._waiting.pop(kind, None) is not None   # popped: the new one goes last
            self._waiting[kind] = item
            self._changed.notify()
            return replaced

    def take(self) -> tuple[str, object] | None:
        """What changes the goal first (goal, capture, saved goal: in the order put), else the waiting current
        image; None once closed."""
        with self._changed:
            while not self._waiting and not self.closed:
                self._changed.wait()
            if self.closed:
                return None
            kind = next((kind for kind in self._waiting if kind != "current"), "current")
            return kind, self._waiting.pop(kind)

    def close(self) -> None:
        with self._changed:
            self.closed = True
            self._changed.notify_all()


class Health:
    """What /diagnostics says of the answers: frames answered and dropped, the last answers' median latency."""

    def __init__(self):
        self._lock = threading.Lock()
        self._latencies: deque[float] = deque(maxlen=LATENCIES)
        self.answered = self.dropped = 0
        self._dropped_reported = 0   # frames_dropped at the last report: the drops since are the last second's

    def answer(self, latency_s: float) -> None:
        with self._lock:
            self.answered += 1
            self._latencies.append(latency_s)

    def drop(self) -> None:
        with self._lock:
            self.dropped += 1

    def report(self) -> tuple[int, int, int, float | None]:
        """answered, dropped, dropped since the last report, p50 latency in ms (None before an answer)."""
        with self._lock:
            recent, self._dropped_reported = self.dropped - self._dropped_reported, self.dropped
            p50 = statistics.median(self._latencies) * 1e3 if self._latencies else None
            return self.answered, self.dropped, recent, p50


class Capture:
    """One capture_goal call: taken by the first current image after it, answered by the worker."""

    def __init__(self, name: str):
        self.name = name         # the goal_name it was asked under
        self.taken = False       # a current image is on its way to the worker as this goal
        self.done = threading.Event()
        self.success, self.message = False, ""

    def answer(self, success: bool, message: str) -> None:
        self.success, self.message = success, message
        self.done.set()


class RTDNode(Node):
    """Subscribes the two image topics, detects on a worker thread, publishes mask, regions, overlay; takes goals
    from the camera on capture_goal, keeps them by name, reports its health on /diagnostics."""

    def __init__(self, settings: Settings, open_detector):
        super().__init__(NODE_NAME)
        # Any type declared, so that the check below says what is wrong (an integer threshold is one);
        # typed, ROS refused a mismatch with an exception naming no parameter.
        any_type = ParameterDescriptor(dynamic_typing=True)
        self.settings = Settings(**{field.name: setting(field.name, self.declare_parameter(
            field.name, getattr(settings, field.name), any_type).value, getattr(settings, field.name))
            for field in fields(Settings)})
        s = self.settings
        if s.goals_folder:
            make_output_folder(s.goals_folder)
        self.detector = open_detector(s.model or None, s.threads or None, s.backend, s.precision)
        self.goal = None              # the goal's features (or its image, for a model without goal caching)
        self.goal_header = None       # which goal it is, for change_regions: {"stamp", "frame_id", "number"}
        self.goal_name = None         # the name it was taken under (goal_name then), for change_regions
        self._goals_read = 0
        self._no_goal = "no goal image yet"   # why self.goal is None
        self.health = Health()
        self._capture: Capture | None = None   # the capture_goal call waiting for a current image
        self._capture_lock = threading.Lock()   # the service's thread, the subscriptions' and the worker's
        self._slot = LatestOnly()
        if s.goals_folder:   # the goal kept under goal_name by the node before: restarting keeps the goals
            self._slot.put("saved", s.goal_name)
        self._subscribed: list[str] = []   # "topic (reliability, durability)" of each subscription
        self.topics = {
            "goal": self._subscribe("goal_image", GOAL_QOS, self._on_goal),
            "current": self._subscribe("current_image", CURRENT_QOS, self._on_current)}
        self.mask_pub = self.create_publisher(Image, "change_mask", 10)
        self.regions_pub = self.create_publisher(String, "change_regions", 10)
        self.overlay_pub = self.create_publisher(Image, "change_overlay", 10) if s.overlay else None
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # On a node of its own, spun by an executor of its own: its callback waits for the worker while this
        # node's subscriptions go on. One multi-threaded executor for both added 90-380 ms to every answer
        # (benchmarks/ros_overhead.py: rclpy's MultiThreadedExecutor against 3.5 ms single-threaded).
        self.service_node = Node(f"{NODE_NAME}_capture", namespace=self.get_namespace(), context=self.context)
        self.service_node.create_service(Trigger, "capture_goal", self._capture_goal)
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._set_parameters)
        self._worker = threading.Thread(target=self._work, name="rtd_edge-detect", daemon=True)
        self._worker.start()
        self.get_logger().info(f"ready: {self.detector.name} on {self.detector.runs_on}; "
                               + ", ".join(self._subscribed))

    def _subscribe(self, base: str, qos: QoSProfile, callback) -> str:
        """Subscribe ``base`` in the image_transport chosen, its QoS overridable; the topic's name, for logs.
        A compressed topic is named as image_transport names it, after the base name is remapped, so that
        ``-r current_image:=/camera/image_raw`` subscribes /camera/image_raw/compressed."""
        transport = self.settings.image_transport
        suffix = "" if transport == "raw" else f"/{transport}"
        topic = f"{self.resolve_topic_name(base)}{suffix}" if suffix else base
        try:   # a copy: rclpy writes the overrides into the profile it is given
            subscription = self.create_subscription(TRANSPORTS[transport], topic, callback, copy.copy(qos),
                                                    qos_overriding_options=QOS_OVERRIDES)
        except (RuntimeError, ParameterException) as err:   # a qos_overrides parameter rclpy refuses
            raise InputError(f"{base}'s QoS: {first_line(err)}") from None
        # Said once ready, overrides applied: a QoS that does not match the camera's is the usual reason
        # a node hears nothing.
        profile = subscription.qos_profile
        self._subscribed.append(f"{subscription.topic_name} ({profile.reliability.name.lower().replace('_', ' ')}, "
                                f"{profile.durability.name.lower().replace('_', ' ')})")
        return base + suffix

    def _on_goal(self, msg: Image | CompressedImage) -> None:
        self._slot.put("goal", (msg, self.settings.goal_name))   # named as goal_name is when it arrives

    def _on_current(self, msg: Image | CompressedImage) -> None:
        """A current image: the goal a capture_goal call waits for, else one to answer (replacing the one
        still waiting, which is then dropped)."""
        arrived = time.monotonic()
        with self._capture_lock:
            capture = self._capture
            if capture is not None and not capture.taken:
                capture.taken = True
                self._slot.put("capture", (msg, capture))
                return
        if self._slot.put("current", (msg, arrived)):
            self.health.drop()

    def _capture_goal(self, _request, response):
        """capture_goal: the next current image becomes the goal. Waits (on its own thread) for the worker to
        have taken it, or capture_timeout seconds for none to arrive."""
        capture, timeout = Capture(self.settings.goal_name), self.settings.capture_timeout
        with self._capture_lock:
            self._capture = capture
        if not capture.done.wait(timeout):
            with self._capture_lock:
                if not capture.taken:
                    self._capture = None
                    capture.answer(False, f"no image arrived on {self.topics['current']} within {timeout:g} s; "
                                   "the goal is unchanged")
            capture.done.wait()   # taken: the worker answers once it has encoded (or refused) it
        response.success, response.message = capture.success, capture.message
        return response

    def refuse_capture(self, reason: str) -> None:
        """Answer a capture_goal call that no current image has reached yet (the node is stopping)."""
        with self._capture_lock:
            if self._capture is not None and not self._capture.taken:
                self._capture.answer(False, reason)
                self._capture = None

    def _set_parameters(self, parameters) -> SetParametersResult:
        """Parameters set at run time: those in LIVE checked and applied together, any other setting refused
        with the reason (ROS's own parameters, use_sim_time, are not ours to judge). A new goal_name switches
        to the goal kept under it (read by the worker)."""
        changes = {}
        for name, value in ((p.name, p.value) for p in parameters if p.name in vars(self.settings)):
            if name not in LIVE:
                return SetParametersResult(successful=False, reason=f"{name} is read once, at start: restart "
                                           f"the node to change it (at run time: {', '.join(LIVE)})")
            try:
                changes[name] = setting(name, value, getattr(self.settings, name))
            except InputError as err:
                return SetParametersResult(successful=False, reason=str(err))
        if changes.get("overlay") and self.overlay_pub is None:
            self.overlay_pub = self.create_publisher(Image, "change_overlay", 10)
        switch = changes.get("goal_name", self.settings.goal_name) != self.settings.goal_name
        self.settings = replace(self.settings, **changes)   # one assignment: the worker sees all or none
        if switch:
            self._slot.put("saved", self.settings.goal_name)
        return SetParametersResult(successful=True)

    def stop(self) -> None:
        """End the worker thread (after its current message) and release the detector."""
        self._slot.close()
        self._worker.join()
        self.detector.close()

    # What a refused item of each kind was, for the log line.
    _WHAT = {"goal": "a goal image", "current": "a current image", "capture": "the captured image",
             "saved": "the saved goal"}

    def _work(self) -> None:
        handlers = {"goal": self._set_goal, "current": self._detect, "capture": self._capture_from,
                    "saved": self._read_saved}
        while (item := self._slot.take()) is not None:
            kind, payload = item
            try:
                handlers[kind](payload)
            except RTDError as err:   # bad input: one line, dropped; the node answers the next one
                self._refused(kind)
                self.get_logger().warning(f"dropped {self._WHAT[kind]}: {err}")
            except Exception as err:   # a bug of ours: said so, and the worker (and the node) go on
                self._refused(kind)
                self.get_logger().error(f"dropped {self._WHAT[kind]}: internal error: {type(err).__name__}: "
                                        f"{first_line(err)}")

    def _refused(self, kind: str) -> None:
        if kind == "current":   # a frame the robot waited for an answer to: dropped (a goal is no frame)
            self.health.drop()

    def _encoded(self, image: np.ndarray):
        """The goal as the detector compares with it: encoded once (goal caching), else the image itself."""
        return self.detector.encode_goal(image, align=self.settings.align) if self.detector.caches_goals else image

    def _use(self, goal, name: str, stamp: tuple[int, int], frame_id: str) -> None:
        self._goals_read += 1
        self.goal_header = {"stamp": {"sec": stamp[0], "nanosec": stamp[1]}, "frame_id": frame_id,
                            "number": self._goals_read}
        self.goal, self.goal_name = goal, name

    def _goal_path(self, name: str) -> Path:
        return Path(self.settings.goals_folder, f"{name}.png")

    def _keep(self, image: np.ndarray, name: str) -> str:
        """Write the goal as goals_folder/NAME.png (lossless, atomically: never half a file); how it went."""
        if not self.settings.goals_folder:
            return "not kept on disk (no goals_folder)"
        save_image(self._goal_path(name), image)
        return f"kept as {self._goal_path(name)}"

    def _set_goal(self, payload) -> None:
        msg, name = payload
        start = time.perf_counter()
        # Before reading it: a goal refused below leaves no goal, as the one before is no longer the robot's.
        self.goal, self._no_goal = None, "the last goal image was refused"
        image = image_of(msg, self.topics["goal"])
        self._use(self._encoded(image), name, (msg.header.stamp.sec, msg.header.stamp.nanosec), msg.header.frame_id)
        how = "encoded" if self.detector.caches_goals else "read"
        try:   # in use even if it cannot be kept: it is the robot's goal now
            kept = self._keep(image, name)
        except RTDError as err:
            kept = f"NOT kept: {err}"
        self.get_logger().info(f"new goal image {how} in {(time.perf_counter() - start) * 1e3:.0f} ms "
                               f"as goal {name!r}, {kept}")

    def _capture_from(self, payload) -> None:
        """A capture_goal's current image: the goal if it reads, encodes and is kept; else the goal before stays
        (the caller is told, unlike a goal_image message's sender)."""
        msg, capture = payload
        try:
            start = time.perf_counter()
            image = image_of(msg, self.topics["current"])
            goal = self._encoded(image)
            kept = self._keep(image, capture.name)
            self._use(goal, capture.name, (msg.header.stamp.sec, msg.header.stamp.nanosec), msg.header.frame_id)
            text = (f"goal {capture.name!r} taken from {self.topics['current']} ({image.shape[1]}x{image.shape[0]}, "
                    f"frame_id {msg.header.frame_id!r}), {kept}")
            self.get_logger().info(f"{text}; encoded in {(time.perf_counter() - start) * 1e3:.0f} ms")
            capture.answer(True, text)
        except Exception as err:
            capture.answer(False, f"{first_line(err)}; the goal is unchanged")
            raise
        finally:
            with self._capture_lock:
                if self._capture is capture:
                    self._capture = None

    def _read_saved(self, name: str) -> None:
        """Switch to the goal kept under ``name`` (at start, or goal_name set); none kept: no goal until one is
        captured or published, as comparing this viewpoint with another's goal would mark the room changed."""
        path = self._goal_path(name)
        self.goal = None
        if not self.settings.goals_folder or not path.is_file():
            where = f"in {self.settings.goals_folder}" if self.settings.goals_folder else "(no goals_folder)"
            self._no_goal = f"no goal kept as {name!r} {where}: call capture_goal or publish goal_image"
            self.get_logger().info(f"goal_name {name!r}: {self._no_goal}")
            return
        self._no_goal = f"the goal kept as {name!r} could not be read"
        start = time.perf_counter()
        image = load_image(path)
        mtime = path.stat().st_mtime_ns   # its stamp: when it was kept (the file has no header)
        self._use(self._encoded(image), name, (mtime // 10**9, mtime % 10**9), "")
        how = "encoded" if self.detector.caches_goals else "read"
        took = (time.perf_counter() - start) * 1e3
        self.get_logger().info(f"goal {name!r} read from {path}, {how} in {took:.0f} ms")

    def _detect(self, payload) -> None:
        msg, arrived = payload
        if self.goal is None:
            self.health.drop()
            self.get_logger().warning(f"current image dropped: {self._no_goal}; answering again once a goal image "
                                      "is read", throttle_duration_sec=10.0)   # not one line per frame of a camera
            return
        s, goal, goal_header, goal_name = self.settings, self.goal, self.goal_header, self.goal_name
        threshold = s.threshold if s.threshold >= 0 else None
        current = image_of(msg, self.topics["current"])
        result = self.detector.detect(goal, current, threshold=threshold, min_area=s.min_area, align=s.align,
                                      min_difference=s.min_difference)
        if result.alignment is not None and not result.alignment.aligned:
            self.get_logger().warning(f"current image not aligned ({result.alignment.reason}): detected as it is",
                                      throttle_duration_sec=10.0)   # not one line per frame of a camera
        self.mask_pub.publish(image_msg(result.mask.view(np.uint8) * np.uint8(255), "mono8", msg.header))
        report = {**run_report(self.detector.name, threshold, s.min_area, s.min_difference), **result.to_dict(),
                  "goal": goal_header, "goal_name": goal_name}
        self.regions_pub.publish(String(data=json.dumps(report)))
        if s.overlay:
            self.overlay_pub.publish(image_msg(render_overlay(current, result), "bgr8", msg.header))
        self.health.answer(time.monotonic() - arrived)

    def _publish_diagnostics(self) -> None:
        """One DiagnosticStatus, as diagnostic_aggregator and rqt_robot_monitor read them: WARN while there is
        no goal or after frames dropped in the last second."""
        answered, dropped, recent, p50 = self.health.report()
        problem = (f"no goal: {self._no_goal}" if self.goal is None
                   else f"{recent} frame{'s' * (recent != 1)} dropped in the last second" if recent else "")
        model = model_label(self.detector.name)   # "small", as change_regions' model_name
        values = {"backend": self.detector.runs_on, "model": model, "model_file": self.detector.name,
                  "goal_name": self.settings.goal_name, "latency_p50_ms": "n/a" if p50 is None else f"{p50:.1f}",
                  "frames_answered": str(answered), "frames_dropped": str(dropped),
                  "align": "on" if self.settings.align else "off"}
        status = DiagnosticStatus(level=DiagnosticStatus.WARN if problem else DiagnosticStatus.OK,
                                  name=f"{NODE_NAME}: detector", message=problem or "answering", hardware_id=model,
                                  values=[KeyValue(key=key, value=value) for key, value in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_pub.publish(array)


@contextlib.contextmanager
def spinning(*nodes: Node):
    """Each of ``nodes``' callbacks run by a single-threaded executor on a thread of its own for the block;
    after it, the executors are shut down and the threads joined, the first half of rclpy's shutdown order
    (executor, spin thread, node, rclpy: the other way round aborts the process)."""
    executors = [SingleThreadedExecutor() for _ in nodes]
    threads = []
    for node, executor in zip(nodes, executors):
        executor.add_node(node)
        threads.append(threading.Thread(target=executor.spin, name=f"{node.get_name()}-spin", daemon=True))
        threads[-1].start()
    try:
        yield
    finally:
        for executor, thread in zip(executors, threads):
            executor.shutdown()
            thread.join()


def run_node(settings: Settings, ros_args: list[str], open_detector) -> None:
    """Start the node and spin it until Ctrl-C or SIGTERM (raised in this thread by the CLI), then shut
    down in the order rclpy needs: executor, spin thread, node, rclpy."""
    from rclpy.signals import SignalHandlerOptions

    # The CLI's own handlers stop the command; rclpy's would shut the context down under the executor.
    rclpy.init(args=["rtd-edge", "--ros-args", *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = RTDNode(settings, open_detector)
        try:
            with spinning(node, node.service_node):
                try:
                    threading.Event().wait()   # until a signal raises here
                finally:   # the executor waits for a capture_goal call to return before it shuts down
                    node.refuse_capture("the node is stopping; the goal is unchanged")
        finally:
            node.stop()
            node.service_node.destroy_node()
            node.destroy_node()
    finally:
        rclpy.shutdown()
