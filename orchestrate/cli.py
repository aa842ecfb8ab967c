"""Command line: ``aclkit <command> --help``. Each make target calls one of these."""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
from pathlib import Path

from aclkit import recipe as recipes
from aclkit.stages import SCENE_STAGES
from aclkit.fileio import FormatError

log = logging.getLogger("aclkit")


def cmd_dataset(args: argparse.Namespace) -> int:
    from orchestrate.build import StageMissing, build_dataset, summary_table
    from aclkit.stages import StageListError
    from aclkit.executor import ExecutorConfig

    out = Path(args.out) if args.out else Path("data") / recipes.load_recipe(args.recipe).name
    try:
        results = build_dataset(args.recipe, out, stages=tuple(args.stages.split(",")), split=args.split,
                                executor=ExecutorConfig(workers=args.workers, ray_address=args.ray_address))
    except StageMissing as e:
        log.error("%s", e)
        return 3
    except StageListError as e:
        log.error("%s", e)
        return 2
    print(summary_table(results))
    return 0 if all(r.status != "failed" for r in results) else 1


def cmd_recipes(args: argparse.Namespace) -> int:
    for name in recipes.available_recipes():
        r = recipes.load_recipe(name)
        print(f"{name:<16} {r.splits.train:>3} train {r.splits.val:>3} val {r.splits.test:>3} test  {r.description}")
    return 0


def cmd_scenes(args: argparse.Namespace) -> int:
    for spec in recipes.scene_specs(recipes.load_recipe(args.recipe)):
        print(f"{spec.scene_id}\t{spec.split}\t{spec.seed}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from orchestrate.build import verify_dataset
    from aclkit.scene_format import verify_manifest

    folder = Path(args.folder)
    problems = verify_dataset(folder) if (folder / "splits.yaml").is_file() else verify_manifest(folder)
    for p in problems:
        print(p)
    print("complete and intact" if not problems else f"{len(problems)} problem(s)")
    return 0 if not problems else 1


def cmd_import_7scenes(args: argparse.Namespace) -> int:
    from aclkit.exchange import import_7scenes, list_7scenes_frames

    names = list_7scenes_frames(args.src)
    if args.first is not None or args.count is not None:
        start = args.first or 0
        names = names[start:start + args.count] if args.count is not None else names[start:]
    done = import_7scenes(args.src, args.out, names, focal=args.focal)
    print(f"imported {len(done)} frames into {args.out}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from aclkit.exchange import export_7scenes, export_ace

    if args.layout == "7scenes":
        names = export_7scenes(args.stream, args.out, invalid_depth=args.invalid_depth)
        print(f"exported {len(names)} frames to {args.out}")
    else:
        counts = export_ace(args.out, args.stream, args.test_stream)
        print(f"exported {counts} frames to {args.out}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from orchestrate.benchrun import run_benchmarks

    return run_benchmarks(args.names)


def cmd_test(args: argparse.Namespace) -> int:
    return subprocess.call([sys.executable, "-m", "pytest", str(recipes.REPO_ROOT / "tests"), *args.pytest_args])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="aclkit", description="Active camera localisation toolkit.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("dataset", help="build (or resume) a recipe's dataset", description=cmd_dataset.__doc__)
    s.add_argument("--recipe", default="mini", help="recipe name in datasets/recipes or a YAML path (default: mini)")
    s.add_argument("--out", default=None, help="dataset folder (default: data/<recipe>)")
    s.add_argument("--stages", default=",".join(SCENE_STAGES),
                   help=f"comma-separated scene stages to run, in order (default: {','.join(SCENE_STAGES)})")
    s.add_argument("--split", choices=list(recipes.SPLITS), default=None, help="build only this split's scenes")
    s.add_argument("--workers", type=int, default=1,
                   help="scenes built at once in local processes (default 1: one after another)")
    s.add_argument("--ray-address", default=None,
                   help="run one task per scene on this Ray cluster ('auto', 'ray://host:10001', or 'local' for a "
                        "private single-machine Ray); default: $RAY_ADDRESS if set, else local processes")
    s.set_defaults(func=cmd_dataset)

    s = sub.add_parser("recipes", help="list the embedded recipes")
    s.set_defaults(func=cmd_recipes)

    s = sub.add_parser("scenes", help="list a recipe's scenes: id, split, seed")
    s.add_argument("--recipe", default="mini")
    s.set_defaults(func=cmd_scenes)

    s = sub.add_parser("verify", help="check a scene or dataset folder against its manifest")
    s.add_argument("folder")
    s.set_defaults(func=cmd_verify)

    s = sub.add_parser("import-7scenes", help="import 7-Scenes frames into a stream folder of our format")
    s.add_argument("src", help="folder of frame-XXXXXX.{color.png|jpg,depth.png,pose.txt}")
    s.add_argument("out", help="stream folder to write")
    s.add_argument("--first", type=int, default=None, help="index of the first frame to import")
    s.add_argument("--count", type=int, default=None, help="number of frames to import")
    s.add_argument("--focal", type=float, default=None, help="focal length in pixels when there is no camera-intrinsics.txt")
    s.set_defaults(func=cmd_import_7scenes)

    s = sub.add_parser("export", help="export a stream to the 7-Scenes or ACE/DSAC* layout")
    s.add_argument("layout", choices=["7scenes", "ace"])
    s.add_argument("stream", help="stream folder (e.g. <scene>/basis/seq-50cm-60deg)")
    s.add_argument("out")
    s.add_argument("--test-stream", default=None, help="ACE only: stream for the test split")
    s.add_argument("--invalid-depth", type=int, default=65535, choices=[0, 65535],
                   help="7-Scenes only: code for invalid depth (default 65535, as the original release)")
    s.set_defaults(func=cmd_export)

    from eval import cli as eval_cli  # these register their own sub-commands and options
    from orchestrate import real_scene
    from pipeline import qa_stage
    from policy.relocaliser import tool as relocalise_tool

    real_scene.add_parser(sub)
    qa_stage.add_parser(sub)
    relocalise_tool.add_parser(sub)
    eval_cli.add_parser(sub)

    s = sub.add_parser("bench", help="run benchmarks; each writes benchmarks/results/<name>.json")
    s.add_argument("names", nargs="*", help="benchmark names (default: all)")
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("test", help="run the test suite (pytest)")
    s.add_argument("pytest_args", nargs=argparse.REMAINDER, help="passed to pytest")
    s.set_defaults(func=cmd_test)
    return p


# Exit status of a command whose reader went away (`aclkit scenes | head`): what a Unix tool killed by
# SIGPIPE reports (128 + 13), so a shell pipeline reads it as the usual early end, with nothing printed.
EXIT_BROKEN_PIPE = 141


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        code = args.func(args)
        sys.stdout.flush()  # inside the try: a reader gone before the exit-time flush is a closed pipe too
        return code
    except FormatError as e:
        log.error("%s", e)
        return 2
    except BrokenPipeError:
        # Python would flush stdout again at exit and print a second BrokenPipeError: point it at /dev/null.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
