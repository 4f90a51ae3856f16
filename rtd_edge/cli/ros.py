"""``rtd-edge ros``: run the detector as a ROS 2 node (rtd_edge/runtime/ros_node.py)."""

from __future__ import annotations

import argparse

from rtd_edge.cli import (DEFAULT_MODEL_HELP, MODEL_HELP, add_min_difference_argument, model_argument,
                          settle_min_difference)


def register(sub: argparse._SubParsersAction) -> None:
    from rtd_edge.runtime.backends import add_arguments

    p = sub.add_parser("ros", help="run as a ROS 2 node: goal_image + current_image in, change_mask out",
                       description="A ROS 2 node named rtd_edge (the [ros] extra): subscribes goal_image "
                                   "(transient-local) and current_image (sensor_msgs/Image, best effort; their "
                                   "/compressed topics with --ros-args -p image_transport:=compressed), publishes "
                                   "change_mask (mono8), change_regions (std_msgs/String, infer --json's JSON) "
                                   "and with --overlay change_overlay (bgr8), and /diagnostics at 1 Hz; its "
                                   "capture_goal service (std_srvs/Trigger) takes the next current image as the "
                                   "goal. Each option is also a ROS parameter "
                                   "(--ros-args -p threshold:=0.4); ROS arguments go after --ros-args "
                                   "(-r current_image:=/camera/image). Stops on Ctrl-C or SIGTERM.")
    p.add_argument("--model", type=model_argument, help=f"{MODEL_HELP} {DEFAULT_MODEL_HELP}")
    add_arguments(p)
    p.add_argument("--threshold", type=float, help="changed where the probability exceeds T (default: argmax)")
    p.add_argument("--min-area", type=int, help="drop regions of fewer pixels (of the current image) (default: 20, "
                                                "as infer's)")
    add_min_difference_argument(p)
    p.add_argument("--overlay", action="store_true", help="also publish change_overlay")
    p.add_argument("--align", action="store_true",
                   help="register each current image to the goal before detecting (as infer --align); pixels the "
                        "goal does not see are never marked changed")
    p.add_argument("--goals-folder", default="", metavar="FOLDER",
                   help="keep each goal as FOLDER/NAME.png and start with the one kept under --goal-name "
                        "(default: keep none)")
    p.add_argument("--goal-name", default="goal", metavar="NAME",
                   help="the goal compared, and the name a new goal is kept under; set goal_name while it runs to "
                        "switch viewpoints")
    p.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                   help="the rest of the command line goes to ROS (remappings, parameters, log levels)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtd_edge.errors import InputError
    from rtd_edge.runtime.detector import check_min_area, check_threads, check_threshold
    from rtd_edge.runtime.regions import SMALLEST_TARGET_PX

    if args.min_area is None:
        args.min_area = SMALLEST_TARGET_PX
    check_threads(args.threads)
    check_threshold(args.threshold)
    check_min_area(args.min_area)
    settle_min_difference(args)
    try:
        from rtd_edge.runtime.ros_node import Settings, run_node
    except ImportError:
        raise InputError("rtd-edge ros needs ROS 2's Python packages: pip install 'rtd-edge[ros]'") from None
    from rtd_edge.runtime.backends import open_detector

    settings = Settings(model=str(args.model or ""), backend=args.backend, precision=args.precision,
                        threads=args.threads or 0,
                        threshold=-1.0 if args.threshold is None else args.threshold, min_area=args.min_area,
                        min_difference=args.min_difference, overlay=args.overlay, align=args.align,
                        goals_folder=args.goals_folder, goal_name=args.goal_name)
    run_node(settings, args.ros_args, open_detector)
    return 0
