"""The `kpam-bt` command line: the argument contract for every command, dispatched lazily.

Each command's arguments are declared here (scripts and checks rely on these names); its work
lives in the module named by its handler, imported only when the command runs, so
`kpam-bt --help` and `kpam-bt show` stay fast. A handler takes the parsed arguments and returns
the exit code. A `UserInputError` becomes one line per problem on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from kpam_bt.errors import UserInputError

TASKS_HELP = "a shipped task name (mug_on_shelf, mug_on_rack, shoe_on_rack) or a task YAML file"
PERCEPTION_STAGES = ("learned", "oracle")
START_POSES = ("upright", "lying", "any")  # kpam_bt.world.cell.OBJECT_POSES, not imported here (pybullet)
PROTOCOLS = ("paper", "soak")  # kpam_bt.eval.protocol.PROTOCOLS, not imported here
FAULT_HELP = (
    "inject a fault, NAME[:PARAM] (kpam_bt/eval/faults.py): nudge, slip, gripper_no_close, depth_dropout, occlusion, "
    "keypoint_swap, planner_fail, knock_off"
)
START_POSE_HELP = "how the object starts on the table (default: the task's own scene.object_pose)"
PERCEPTION_HELP = (
    "learned: the shipped segmentation and keypoint networks (default); oracle: an ablation that READS GROUND-TRUTH "
    "keypoints through the camera (the upper bound), with the geometric segmenter"
)


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad option is one line and exit code 2, without the usage block."""

    def error(self, message: str) -> None:  # noqa: D102 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message}\n")


def _handler(target: str):
    def run(args: argparse.Namespace) -> int:
        module_name, function_name = target.split(":")
        return getattr(importlib.import_module(module_name), function_name)(args)

    return run


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="kpam-bt", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    scene = commands.add_parser("scene", help="build the cell with one object and record it in rerun")
    scene.add_argument("task", help=TASKS_HELP)
    scene.add_argument("--seed", type=int, default=0)
    scene.add_argument("--object", dest="object_dir", help="an object asset directory (object.yaml)")
    scene.add_argument("--rerun", dest="rerun_path", required=True, help="the .rrd file to write")
    scene.set_defaults(run=_handler("kpam_bt.world.scene_cmd:main"))

    run = commands.add_parser("run", help="run one trial of a task through its behaviour tree")
    run.add_argument("task", help=TASKS_HELP)
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--tree", help="the tree to run (default: the task's own)")
    run.add_argument("--object", dest="object_dir", help="an object asset directory (object.yaml)")
    run.add_argument("--rerun", dest="rerun_path", help="write a recording of the trial to this .rrd file")
    run.add_argument("--json", action="store_true", help="print the result as one JSON object on the last line")
    run.add_argument("--fault", help=FAULT_HELP)
    run.add_argument("--perception", choices=PERCEPTION_STAGES, default="learned", help=PERCEPTION_HELP)
    run.add_argument("--start-pose", choices=START_POSES, help=START_POSE_HELP)
    run.set_defaults(run=_handler("kpam_bt.eval.trial_cmd:main"))

    evaluate = commands.add_parser("eval", help="run a campaign of trials and report success rates (writes report.html)")
    evaluate.add_argument("task", nargs="?", help=TASKS_HELP + " (none with --protocol)")
    evaluate.add_argument("--protocol", choices=PROTOCOLS, help="paper: the kPAM paper's evaluation on test-split objects (shoe_on_rack 20 x 5, mug_on_shelf 40 x (2 upright + 2 lying), mug_on_rack 30 x 5 with 5 small mugs); soak: 500 trials over the three tasks in one pool (check with `kpam-bt soak DIR`); one campaign folder per task under --out (default runs/PROTOCOL); see --dry-run")
    evaluate.add_argument("--dry-run", action="store_true", help="with --protocol: print the trial plan (tasks, starts, objects, seeds) and run nothing")
    evaluate.add_argument("--trials", type=int, help="trials per tree and stage: trial i is seed i on test object i (default 20; not with --protocol)")
    evaluate.add_argument("--workers", type=int, default=1, help="worker processes, each running one trial at a time")
    evaluate.add_argument("--tree", action="append", dest="trees", help="a tree to evaluate (repeatable); with --protocol, each runs on the task it is made for")
    evaluate.add_argument("--objects", dest="objects_dir", help="a folder of object asset directories")
    evaluate.add_argument("--out", dest="out_dir", help="the results folder (never overwritten; default runs/eval, with --protocol runs/PROTOCOL)")
    evaluate.add_argument("--json", action="store_true")
    evaluate.add_argument("--perception", choices=PERCEPTION_STAGES, action="append", dest="perception", help=PERCEPTION_HELP + " (repeatable: stages side by side)")
    evaluate.add_argument("--start-pose", choices=START_POSES, help=START_POSE_HELP)
    evaluate.add_argument("--resume", action="store_true", help="continue the campaign in --out, skipping its finished trials (the options must match its config.json)")
    evaluate.add_argument("--trial-timeout-s", type=float, default=300.0, help="wall-clock limit of one trial: past it, its worker is killed and the trial recorded as TRIAL_TIMEOUT (default 300)")
    evaluate.add_argument("--fault", help=FAULT_HELP + "; once in every trial, recorded in config.json (not with --protocol)")
    evaluate.add_argument("--record", choices=("failures", "all", "none"), default="failures", help="rerun recordings (.rrd) in the run's recordings/: of failed trials (run again with a recording; the default), of all, or none")
    evaluate.add_argument("--backend", choices=("local", "ray"), default="local", help="where the workers run: local, this machine's processes (the default); ray, Ray actors on a local Ray instance or, with --address, a Ray cluster (pip install -e '.[ray]')")
    evaluate.add_argument("--address", help="with --backend ray: the Ray cluster's head, HOST:PORT (`ray start --head` prints it; run eval on a node of the cluster); --out must be a folder every node sees")
    evaluate.set_defaults(run=_handler("kpam_bt.eval.campaign_cmd:main"))

    report = commands.add_parser("report", help="one HTML page with plots from a campaign folder (kpam-bt eval --out)")
    report.add_argument("folder", help="a folder kpam-bt eval wrote (its campaigns, and those in the folders directly under it)")
    report.add_argument("--out", dest="out_path", help="the page to write (default: FOLDER/report.html)")
    report.set_defaults(run=_handler("kpam_bt.eval.report_cmd:main"))

    soak = commands.add_parser("soak", help="the reliability figures of a `kpam-bt eval --protocol soak` run: crashes, hangs, memory, rerun")
    soak.add_argument("folder", help="the folder of a protocol run (kpam-bt eval --protocol soak --out DIR)")
    soak.add_argument("--against", help="the same protocol run again: the same seeds must give the same results")
    soak.add_argument("--json", action="store_true")
    soak.set_defaults(run=_handler("kpam_bt.eval.soak:main"))

    solve = commands.add_parser("solve", help="solve a kPAM spec for T_action given world-frame keypoints")
    solve.add_argument("spec", help="a task file (its kpam part is used) or a bare kPAM spec")
    solve.add_argument("--keypoints", required=True, help="JSON mapping keypoint names to world [x, y, z]")
    solve.add_argument("--fixtures", help="YAML or JSON giving fixture frame poses (default: the shipped cell)")
    solve.add_argument("--json", action="store_true")
    solve.set_defaults(run=_handler("kpam_bt.kpam.solve_cmd:main"))

    bench = commands.add_parser("bench", help="benchmarks: medians and ratios measured side by side")
    bench.add_argument("which", choices=["solver", "ik", "cell", "trial", "perception", "collision", "trajectory", "planner", "path_check"])
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--count", type=int, help="problems per benchmark (default: the benchmark's own)")
    bench.add_argument("--seed", type=int, default=0)
    bench.set_defaults(run=_handler("kpam_bt.bench_cmd:main"))

    for name, help_text in (("trees", "list installed trees"), ("skills", "list installed skills")):
        listing = commands.add_parser(name, help=help_text)
        listing.set_defaults(run=_handler(f"kpam_bt.registry_cmd:main_{name}"))
    show = commands.add_parser("show", help="draw a tree (unicode), no simulator needed")
    show.add_argument("tree")
    show.add_argument("--task", help="the task to build the tree for (default: the tree's own)")
    show.set_defaults(run=_handler("kpam_bt.registry_cmd:main_show"))

    objects = commands.add_parser("objects", help="object categories and instances")
    objects_commands = objects.add_subparsers(dest="objects_command", required=True, parser_class=_Parser)
    generate = objects_commands.add_parser(
        "generate", help="write generated instances as asset directories",
        description="Write generated instances as asset directories. An instance folder already in --out is left "
                    "as it is when its files are exactly what would be generated; when they differ (edited), the "
                    "command refuses (exit 2, nothing written) unless --force.",
    )
    generate.add_argument("category")
    generate.add_argument("--split", choices=["train", "test"], required=True)
    generate.add_argument("--count", type=int, required=True)
    generate.add_argument("--out", dest="out_dir", required=True)
    generate.add_argument("--start", type=int, default=0, help="index of the first instance")
    generate.add_argument("--force", action="store_true", help="replace instance folders in --out that differ from the generated ones")
    generate.set_defaults(run=_handler("kpam_bt.world.objects.generate_cmd:main"))

    data = commands.add_parser("data", help="labelled RGB-D training data for the perception networks")
    data_commands = data.add_subparsers(dest="data_command", required=True, parser_class=_Parser)
    frames = data_commands.add_parser("generate", help="render labelled frames in the cell (shards + manifest)")
    frames.add_argument("category")
    frames.add_argument("--split", choices=["train", "test"], default="train")
    frames.add_argument("--count", type=int, required=True, help="frames to render")
    frames.add_argument("--out", dest="out_dir", required=True, help="the dataset folder (resumed if it holds this run)")
    frames.add_argument("--seed", type=int, default=0)
    frames.add_argument("--workers", type=int, default=1)
    frames.set_defaults(run=_handler("kpam_bt.perception.data.generate_cmd:main"))

    train = commands.add_parser("train", help="train a perception network from scratch on generated data")
    train.add_argument("kind", choices=["segmentation", "keypoints"])
    train.add_argument("--category", help="the object category (keypoints; segmentation serves every category given)")
    train.add_argument("--data", dest="data_dirs", action="append", required=True, help="a dataset folder (repeatable)")
    train.add_argument("--out", dest="out_path", required=True, help="the checkpoint to write (.pt; its card beside it)")
    train.add_argument("--head", choices=["votes", "mankey"], default="votes", help="keypoints: 3D votes with confidence, or the mankey baseline")
    train.add_argument("--minutes", type=float, help="wall-clock training budget (default: the kind's own)")
    train.add_argument("--seed", type=int, default=0)
    train.set_defaults(run=_handler("kpam_bt.perception.learned.train_cmd:main"))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # One BLAS thread: the work here is many small matrices, where OpenBLAS threads only contend.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except UserInputError as error:
        for problem in error.problems:
            print(f"kpam-bt {args.command}: error: {problem}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`kpam-bt ... | head`): what it read was all it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's flush finds no pipe
        return 0


if __name__ == "__main__":
    sys.exit(main())
