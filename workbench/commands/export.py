"""``workbench export``: the trained actors for deployment (torch-free JSON and ONNX)."""

from __future__ import annotations

import argparse

HELP = "export a run's actors to dammrl.actors/1 (numpy, no torch) and ONNX"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN", help="run directory written by 'workbench train'")
    parser.add_argument("--out", default=None, metavar="DIR", help="output directory (default RUN/)")
    parser.add_argument("--no-onnx", action="store_true", help="write only actors.json")


def run(args: argparse.Namespace) -> int:
    from rl.export import export_run

    for name, path in export_run(args.run_dir, args.out, onnx=not args.no_onnx).items():
        print(f"{name}: {path}")
    return 0
