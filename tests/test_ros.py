"""`rtd-edge ros` on a real ROS 2 graph, in a network namespace with loopback only (nothing reaches the
host's network; DDS discovery sends to every interface it sees). Needs root for unshare, as CI has:
where unshare is refused, these tests fail saying so."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import rtd_edge.cli
import rtd_edge.errors
from rtd_edge.model.contract import reference_pair

pytestmark = pytest.mark.slow   # the slow tier: pytest --slow, scripts/test.sh

SCENARIO = Path(__file__).with_name("ros_scenario.py")
# A fresh network namespace with loopback alone (multicast on, which DDS discovery uses), a private
# /dev/shm, and a check that lo is the only interface before anything starts.
NAMESPACE = ('ip link set lo up && ip link set lo multicast on && mount -t tmpfs tmpfs /dev/shm && '
             'test "$(ip -o link | wc -l)" = 1 && ip -o link | grep -q " lo:" && exec "$@"')


def in_loopback_namespace(*command: str, timeout: float = 240) -> subprocess.CompletedProcess:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.fail("the ROS tests need unshare and ip (util-linux, iproute2) to keep DDS off the network")
    process = subprocess.Popen(["unshare", "-n", "-m", "--propagation", "private", "sh", "-c", NAMESPACE, "sh",
                                *command], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    try:
        out, err = process.communicate(timeout=timeout)
    finally:   # on a timeout (or any failure here), nothing of it is left running: the node included
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    result = subprocess.CompletedProcess(process.args, process.returncode, out, err)
    if "unshare failed" in result.stderr or "Operation not permitted" in result.stderr:
        pytest.fail(f"cannot make a loopback-only network namespace here (root needed): {result.stderr.strip()}")
    return result


def test_the_namespace_has_loopback_only():
    result = in_loopback_namespace("ip", "-o", "link")
    assert result.returncode == 0, result.stderr
    assert [line.split(":")[1].strip() for line in result.stdout.splitlines()] == ["lo"]


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    """The scenario's report, and infer's mask and JSON for the same pair and model."""
    folder = tmp_path_factory.mktemp("ros")
    goal, current = (str(p) for p in reference_pair())
    assert rtd_edge.cli.main(["infer", goal, current, "--model", "small", "--backend", "onnxruntime",
                              "-o", str(folder / "mask.png"), "--json", str(folder / "r.json")]) == 0
    result = in_loopback_namespace(sys.executable, str(SCENARIO), goal, current, "--", "--model", "small",
                                   "--backend", "onnxruntime", "--overlay")
    assert result.returncode == 0, result.stderr + result.stdout
    report = json.loads(result.stdout.strip().splitlines()[-1])
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_UNCHANGED)
    return report, mask, json.loads((folder / "r.json").read_text())


def test_the_mask_is_infers_byte_for_byte(scenario):
    report, mask, _ = scenario
    assert np.array_equal(np.array(report["first_mask"], np.uint8), mask)
    # The same current as rgb8 and as bgr16 gives the same mask; all three answered, all mono8.
    assert [(m["encoding"], m["same_as_first"]) for m in report["masks"]] == [("mono8", True)] * 3
    assert {(tuple(m["shape"]), m["frame_id"]) for m in report["masks"]} == {(mask.shape, "camera_optical")}


def test_with_overlay_each_answer_has_one_at_the_current_images_size_and_header(scenario):
    report, mask, _ = scenario
    assert report["overlays"] == [{"encoding": "bgr8", "shape": list(mask.shape), "frame_id": "camera_optical"}] * 3


def test_the_regions_json_is_infers(scenario):
    report, _, infer_json = scenario
    for published in report["regions"]:
        for key in ("regions", "image_size", "changed_fraction", "model", "threshold", "min_area", "ran_on"):
            if key == "model":
                assert Path(published[key]) == Path(infer_json[key])
            else:
                assert published[key] == infer_json[key], key


def test_the_goal_is_encoded_once_for_every_current_image(scenario):
    report, _, _ = scenario
    # The first goal (published before the node started) for its five answers, then the scenario's new goal.
    assert report["log"].count("new goal image encoded") == 2


def test_each_answer_names_its_goal_and_a_refused_goal_leaves_none(scenario):
    report, _, _ = scenario
    first = {"stamp": {"sec": 42, "nanosec": 0}, "frame_id": "room_goal", "number": 1}
    assert [published["goal"] for published in report["regions"]] == [first] * 3
    assert report["after_set"]["regions"]["goal"] == first
    # The refused goal (8UC3) is said in one line; the current after it is not compared with the old goal.
    new_goal = report["after_set"]["new_goal"]
    assert new_goal["answers_after_refused"] == 0
    assert "dropped a goal image: goal_image: encoding '8UC3' is not supported" in report["log"]
    assert "current image dropped: the last goal image was refused" in report["log"]
    assert new_goal["goal"] == {"stamp": {"sec": 43, "nanosec": 7}, "frame_id": "room_goal_2", "number": 2}


def test_each_bad_message_is_dropped_in_one_line_and_the_node_answers_on(scenario):
    report, _, _ = scenario
    dropped = [line for line in report["log"].splitlines() if "dropped a current image" in line]
    assert len(dropped) == 4, report["log"]
    for fragment in ("encoding 'yuv422' is not supported", "step 10 is shorter than a row",
                     "bytes of data, expected step x height", "more than the limit of 100 megapixels"):
        assert sum(fragment in line for line in dropped) == 1, (fragment, dropped)
    assert len(report["masks"]) == 3   # and it answered the good one after them


def test_ctrl_c_stops_the_node_cleanly(scenario):
    report, _, _ = scenario
    assert report["exit_code"] == 130, report["log"]
    assert "Traceback" not in report["log"] and report["log"].strip().endswith("rtd-edge ros: interrupted")


def test_parameters_set_at_run_time_apply_or_are_refused_with_the_reason(scenario):
    after = scenario[0]["after_set"]
    assert [ok for ok, _ in after["set"]] == [True, True, True, False, False, False], after["set"]
    assert [reason.split(" is read once")[0] for _, reason in after["set"][3:5]] == ["model", "threads"]
    assert "threshold must be a number between 0 and 1" in after["set"][5][1]
    regions = after["regions"]   # the next answer, at threshold 0.999 without regions under a million pixels
    assert (regions["threshold"], regions["min_area"], regions["regions"]) == (0.999, 1_000_000, [])
    assert after["overlays"] == 0 and after["mask_changed"] == 0


EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "ros_publish_pair.py"
# README's ROS 2 quick start, both terminals in one shell: discovery kept on the machine as it says, the node
# in the background, the example publisher until its answers, then Ctrl-C's SIGINT to the node.
QUICK_START = ('export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; '
               '"$1" -m rtd_edge ros --model small --backend onnxruntime & node=$!; '
               '"$1" "$2" --answers 2 --timeout 150; rc=$?; kill -INT $node; wait $node; '
               'echo "node exit $?" >&2; exit $rc')


def test_the_example_publisher_gets_answers_from_the_node():
    result = in_loopback_namespace("sh", "-c", QUICK_START, "sh", sys.executable, str(EXAMPLE))
    assert result.returncode == 0, result.stderr + result.stdout
    answers = [line for line in result.stdout.splitlines() if line.startswith("answer ")]
    assert len(answers) == 2 and re.fullmatch(r"answer 1: \d+ regions?, \d+\.\d% changed, \d+ ms in the detector "
                                              r"\(goal 'goal'\)", answers[0]), result.stdout
    assert "node exit 130" in result.stderr and "Traceback" not in result.stderr, result.stderr


def start_node(*parameters: str) -> dict:
    """How `rtd-edge ros` with ``parameters`` (-p NAME:=VALUE) ends: stopped by Ctrl-C once ready, or before."""
    args = ["--model", "small", "--backend", "onnxruntime", "--ros-args", *(f for p in parameters for f in ("-p", p))]
    result = in_loopback_namespace(sys.executable, str(SCENARIO), "--start", "--", *args)
    assert result.returncode == 0, result.stderr + result.stdout
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("parameter, line", [
    ("threshold:=2.0", "threshold must be a number between 0 and 1 (None: argmax), got 2.0"),
    ("min_area:=-5", "min_area must be a whole number of pixels, 0 or more, got -5"),
    ("threads:=-1", "threads must be a positive integer up to"),
    ("threshold:=abc", "parameter threshold must be a number, got 'abc'"),
    ("min_area:=2.5", "parameter min_area must be a whole number, got 2.5"),
    ("min_difference:=-3.0", "min_difference must be a number of grey levels from 0 to 255 (0: off), got -3.0"),
    ("overlay:=3", "parameter overlay must be true or false, got 3"),
    ("image_transport:=theora", "parameter image_transport must be raw or compressed, got 'theora'"),
    ("goal_name:=../shelf", "parameter goal_name must be 1 to 64 letters, digits, _ or -, got '../shelf'"),
    ("qos_overrides./current_image.subscription.reliability:=sometimes",
     "current_image's QoS: Unexpected QoS override for policy `reliability`: `sometimes`"),
])
def test_a_parameter_the_cli_would_refuse_stops_the_node_at_start_in_one_line(parameter, line):
    report = start_node(parameter)
    assert report["exit_code"] == 2 and "ready:" not in report["log"], report["log"]
    assert report["log"].count("\n") == 1 and report["log"].startswith(f"rtd-edge ros: error: {line}"), report["log"]


def test_an_integer_threshold_is_a_threshold():
    report = start_node("threshold:=1", "min_area:=20")
    assert report["exit_code"] == 130 and "ready:" in report["log"], report["log"]
    assert report["current_qos"] == "best effort, volatile", report["log"]   # the sensor-data default


def test_qos_overrides_parameters_change_the_current_images_subscription():
    report = start_node("qos_overrides./current_image.subscription.reliability:=reliable")
    assert report["current_qos"] == "reliable, volatile", report["log"]


@pytest.fixture(scope="module")
def compressed(tmp_path_factory):
    """The compressed scenario's report (PNG goal; JPEG, cut JPEG and PNG currents), and infer's masks for
    the goal with each current's file."""
    folder = tmp_path_factory.mktemp("ros_compressed")
    goal, current = (str(p) for p in reference_pair())
    jpeg = folder / "current.jpg"
    assert cv2.imwrite(str(jpeg), cv2.imread(current, cv2.IMREAD_UNCHANGED))
    masks = {}
    for name, path in (("png", current), ("jpeg", str(jpeg))):
        assert rtd_edge.cli.main(["infer", goal, path, "--model", "small", "--backend", "onnxruntime",
                                  "-o", str(folder / f"{name}.png")]) == 0
        masks[name] = cv2.imread(str(folder / f"{name}.png"), cv2.IMREAD_UNCHANGED)
    result = in_loopback_namespace(sys.executable, str(SCENARIO), "--compressed", goal, current, str(jpeg), "--",
                                   "--model", "small", "--backend", "onnxruntime",
                                   "--ros-args", "-p", "image_transport:=compressed")
    assert result.returncode == 0, result.stderr + result.stdout
    return json.loads(result.stdout.strip().splitlines()[-1]), masks


def test_a_compressed_current_gives_infers_mask_for_the_same_file(compressed):
    report, masks = compressed
    for name in ("png", "jpeg"):   # the JPEG's mask is infer's on that JPEG: the node decodes its bytes alike
        assert np.array_equal(np.array(report["masks"][name], np.uint8), masks[name]), name


def test_a_corrupt_compressed_current_is_dropped_in_one_line_and_the_next_answered(compressed):
    report, _ = compressed
    dropped = [line for line in report["log"].splitlines() if "dropped a current image" in line]
    assert dropped == [dropped[0]] and dropped[0].endswith(
        "current_image/compressed: cannot read image (not an image, or corrupt)"), report["log"]
    assert "cut" not in report["masks"] and "png" in report["masks"]
    assert report["exit_code"] == 130 and "Traceback" not in report["log"]


def test_current_images_are_subscribed_best_effort_and_a_best_effort_publisher_is_answered(compressed):
    report, _ = compressed
    # A camera driver's sensor-data publisher (best effort) matches no reliable subscription; the goal stays
    # reliable and transient-local, so that a goal published before the node started arrives.
    assert report["qos"] == {"/current_image/compressed": [["BEST_EFFORT", "VOLATILE"]],
                             "/goal_image/compressed": [["RELIABLE", "TRANSIENT_LOCAL"]]}
    assert {"jpeg", "png"} <= set(report["masks"])   # published best effort, answered


@pytest.fixture(scope="module")
def goals(tmp_path_factory):
    """The --goals scenario's report (goals kept in a folder, captured from the camera, switched by name, a
    restart), the folder, and infer's masks for the goal with the current (shelf's) and for the goal mirrored,
    as the scenario captures it, with the current (table's: the reference pair itself has no change to mark)."""
    folder = tmp_path_factory.mktemp("ros_goals")
    kept = folder / "goals"
    goal, current = (str(p) for p in reference_pair())
    mirrored = str(folder / "mirrored.png")
    assert cv2.imwrite(mirrored, cv2.flip(cv2.imread(goal, cv2.IMREAD_COLOR), 1))
    masks = {}
    for name, pair in (("shelf", (goal, current)), ("table", (mirrored, current))):
        assert rtd_edge.cli.main(["infer", *pair, "--model", "small", "--backend", "onnxruntime",
                                  "-o", str(folder / f"{name}.png")]) == 0
        masks[name] = cv2.imread(str(folder / f"{name}.png"), cv2.IMREAD_UNCHANGED)
    result = in_loopback_namespace(sys.executable, str(SCENARIO), "--goals", str(kept), goal, current, "--",
                                   "--model", "small", "--backend", "onnxruntime")
    assert result.returncode == 0, result.stderr + result.stdout
    return json.loads(result.stdout.strip().splitlines()[-1]), kept, masks


def test_capture_goal_takes_the_next_current_image_and_then_answers_as_infer_does(goals):
    report, kept, masks = goals
    first = report["first"]
    assert first["capture_shelf"] == [True, f"goal 'shelf' taken from current_image (256x256, frame_id "
                                            f"'capture_shelf'), kept as {kept / 'shelf.png'}"]
    shelf = first["shelf"]
    assert np.array_equal(np.array(shelf["mask"], np.uint8), masks["shelf"])   # byte for byte
    assert (shelf["frame_id"], shelf["goal_name"], shelf["goal"]["frame_id"]) == ("current_shelf", "shelf",
                                                                                   "capture_shelf")
    assert report["log"].count("; encoded in") == 2   # each captured goal encoded once, not per answer


def test_capture_goal_without_a_current_image_fails_with_the_reason(goals):
    first = goals[0]["first"]
    assert first["set_timeout"] == [[True, ""], [True, ""]]
    assert first["capture_none"] == [False, "no image arrived on current_image within 0.5 s; the goal is unchanged"]


def test_two_named_goals_are_answered_in_turn_each_answer_naming_its_goal(goals):
    report, _, masks = goals
    first = report["first"]
    assert first["set_table"] == [[True, ""]] and first["set_shelf"] == [[True, ""]]
    assert first["capture_table"][0] and "goal 'table' taken" in first["capture_table"][1]
    assert np.count_nonzero(masks["table"]) > 10_000 > np.count_nonzero(masks["shelf"])   # apart
    for answer, name in ((first["table"], "table"), (first["shelf_again"], "shelf")):
        assert answer["goal_name"] == name
        assert np.array_equal(np.array(answer["mask"], np.uint8), masks[name]), name
    # Back to shelf: the goal kept on disk, read again (a file has no header: frame_id empty), the third goal read.
    assert first["shelf_again"]["goal"]["frame_id"] == "" and first["shelf_again"]["goal"]["number"] == 3
    assert f"goal 'shelf' read from {goals[1] / 'shelf.png'}" in report["log"]


def test_goals_are_kept_as_lossless_pngs_and_nothing_else(goals):
    _, kept, _ = goals
    goal, current = (cv2.imread(str(p), cv2.IMREAD_COLOR) for p in reference_pair())
    assert sorted(p.name for p in kept.iterdir()) == ["shelf.png", "table.png"]   # no temporary file left
    assert np.array_equal(cv2.imread(str(kept / "shelf.png"), cv2.IMREAD_UNCHANGED), goal)
    assert np.array_equal(cv2.imread(str(kept / "table.png"), cv2.IMREAD_UNCHANGED), cv2.flip(goal, 1))


def test_a_restarted_node_answers_against_the_goal_it_kept(goals):
    report, kept, masks = goals
    restarted = report["restarted"]
    assert restarted["goal_name"] == "shelf" and restarted["goal"]["frame_id"] == ""
    assert np.array_equal(np.array(restarted["mask"], np.uint8), masks["shelf"])
    assert f"goal 'shelf' read from {kept / 'shelf.png'}" in report["restart_log"]
    assert (report["exit_code"], report["restart_exit_code"]) == (130, 130)
    assert "Traceback" not in report["log"] + report["restart_log"]


def test_a_bad_goal_name_set_at_run_time_is_refused_with_the_reason(goals):
    refused = goals[0]["first"]["set_bad"]
    assert [ok for ok, _ in refused] == [False] * 5
    for (_, reason), name in zip(refused, ["../shelf", "a b", "x" * 65, ""]):
        assert reason == f"parameter goal_name must be 1 to 64 letters, digits, _ or -, got {name!r}"
    assert refused[4][1].startswith("goals_folder is read once, at start")


def test_diagnostics_say_how_the_node_is_doing(goals):
    report, kept, _ = goals
    first = report["first"]
    keys = {"backend", "model", "model_file", "goal_name", "latency_p50_ms", "frames_answered", "frames_dropped",
            "align"}
    before = first["no_goal_diagnostics"]   # no goal kept yet: WARN, the reason, the frame it did not answer
    assert before["level"] == 1 and set(before["values"]) == keys, before
    assert before["message"] == (f"no goal: no goal kept as 'shelf' in {kept}: call capture_goal or publish "
                                 "goal_image")
    assert {k: before["values"][k] for k in ("goal_name", "frames_answered", "latency_p50_ms")} \
        == {"goal_name": "shelf", "frames_answered": "0", "latency_p50_ms": "n/a"}
    assert int(before["values"]["frames_dropped"]) >= 1
    after = first["diagnostics"]
    values = after["values"]
    assert (after["level"], after["message"], after["hardware_id"], values["model"]) == (0, "answering", "small",
                                                                                       "small"), after
    assert values["model_file"].endswith("small.onnx")
    assert values["backend"].startswith("onnxruntime") and values["align"] == "off" and values["goal_name"] == "shelf"
    assert int(values["frames_answered"]) == first["answered"] >= 3 and int(values["frames_dropped"]) >= 1
    assert float(values["latency_p50_ms"]) > 0


# --- the node's parts, without a graph ----------------------------------------------------------

@pytest.fixture(scope="module")
def ros_node():
    from rtd_edge.runtime import ros_node

    return ros_node


def test_a_new_current_image_replaces_the_waiting_one_and_the_goal_goes_first(ros_node):
    slot = ros_node.LatestOnly()
    for i in range(5):
        slot.put("current", f"current {i}")
    slot.put("goal", "goal")
    assert slot.take() == ("goal", "goal")
    assert slot.take() == ("current", "current 4")   # one waiting, the newest: no queue without bound
    slot.close()
    assert slot.take() is None


def test_what_changes_the_goal_goes_first_in_the_order_put(ros_node):
    slot = ros_node.LatestOnly()
    assert not slot.put("current", "frame")
    for kind, item in (("saved", "shelf"), ("goal", "goal"), ("capture", "capture"), ("saved", "table")):
        slot.put(kind, item)
    assert [slot.take() for _ in range(4)] == [("goal", "goal"), ("capture", "capture"), ("saved", "table"),
                                              ("current", "frame")]
    assert not slot.put("current", "a") and slot.put("current", "b")   # b replaced a: a is a dropped frame


def test_health_counts_answers_and_drops_and_takes_the_median_latency(ros_node):
    health = ros_node.Health()
    assert health.report() == (0, 0, 0, None)
    for latency in (0.010, 0.030, 0.020):
        health.answer(latency)
    health.drop()
    assert health.report() == (3, 1, 1, pytest.approx(20.0))
    assert health.report()[2] == 0   # dropped since the last report: none in the last second
    for _ in range(ros_node.LATENCIES):
        health.answer(0.5)
    assert health.report()[3] == pytest.approx(500.0)   # the last answers only


@pytest.mark.parametrize("name, value, line", [
    ("goal_name", "a.b", "parameter goal_name must be 1 to 64 letters, digits, _ or -, got 'a.b'"),
    ("goal_name", "é", "parameter goal_name must be 1 to 64 letters, digits, _ or -, got 'é'"),
    ("capture_timeout", 0.0, "parameter capture_timeout must be a number of seconds above 0, got 0.0"),
    ("capture_timeout", float("nan"), "parameter capture_timeout must be a number of seconds above 0, got nan"),
    ("capture_timeout", float("inf"), "parameter capture_timeout must be a number of seconds above 0, got inf"),
    ("goals_folder", "/etc/passwd", "parameter goals_folder: /etc/passwd: exists and is not a folder"),
])
def test_goal_parameters_are_checked(ros_node, name, value, line):
    with pytest.raises(rtd_edge.errors.InputError) as err:
        ros_node.setting(name, value, getattr(ros_node.Settings(), name))
    assert str(err.value) == line


def test_goal_names_are_file_names_of_letters_digits_underscore_and_dash(ros_node):
    for name in ("shelf", "Table_2", "cabinet-left", "x" * 64):
        assert ros_node.setting("goal_name", name, "goal") == name
    assert ros_node.setting("capture_timeout", 2, 5.0) == 2.0


@pytest.mark.parametrize("encoding, bigendian", [("mono16", 0), ("mono16", 1), ("rgba16", 1), ("bgra8", 0)])
def test_messages_convert_to_the_images_infer_reads(ros_node, encoding, bigendian):
    from sensor_msgs.msg import Image

    rng = np.random.default_rng(0)
    channels, dtype, reverse = ros_node.ENCODINGS[encoding]
    image = rng.integers(0, np.iinfo(dtype).max, (5, 7, channels), dtype=dtype)
    wire = image[:, :, [2, 1, 0, 3][:channels]] if reverse else image
    wire = wire.astype(wire.dtype.newbyteorder(">" if bigendian else "<"))
    padded = np.zeros((5, wire.shape[1] * channels * wire.itemsize + 3), np.uint8)   # step past the row
    padded[:, :-3] = wire.reshape(5, -1).view(np.uint8)
    msg = Image(height=5, width=7, encoding=encoding, is_bigendian=bigendian, step=padded.shape[1],
                data=padded.tobytes())
    got = ros_node.image_from_msg(msg, "current_image")
    assert got.dtype == dtype and np.array_equal(got, image[:, :, 0] if channels == 1 else image)


def test_without_the_ros_extra_the_command_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "rclpy", None)        # as if not installed: importing it fails
    monkeypatch.delitem(sys.modules, "rtd_edge.runtime.ros_node", raising=False)
    assert rtd_edge.cli.main(["ros"]) == 2
    assert capsys.readouterr().err.strip() == ("rtd-edge ros: error: rtd-edge ros needs ROS 2's Python packages: "
                                               "pip install 'rtd-edge[ros]'")
