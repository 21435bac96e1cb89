"""``workbench export``: the trained actors for deployment (torch-free JSON and ONNX)."""

from __future__ import annotations

import argparse
from pathlib import Path

from workbench import exit_codes
from workbench.commands import _options

HELP = "export a run's actors to dammrl.actors/1 (numpy, no torch) and ONNX"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN", nargs="?", default=None,
                        help="run directory written by 'workbench train' (with --workspace default: the subject's "
                             "newest run)")
    parser.add_argument("--out", default=None, metavar="DIR", help="output directory (default RUN/; in a workspace "
                        "exports/actors-vNNN/)")
    parser.add_argument("--no-onnx", action="store_true", help="write only actors.json")
    _options.add_workspace(parser, workspace_help="export the subject's newest run (unless RUN) and commit the "
                           "actors to its workspace as exports/actors-vNNN/")


@_options.locks_output(_options.run_dir_written, what="training run")
def run(args: argparse.Namespace) -> int:
    from rl.export import export_run

    to_workspace = args.workspace is not None and _options.writes_to_workspace(args)
    run_dir = _options.input_path(args, "run_dir", "runs", None, "", flag="RUN", what="training run")
    if to_workspace:  # a committed run is never written to: the export is an artefact of its own
        ws = _options.workspace(args, create=True)
        with ws.new_artifact("exports", "actors", directory=True, inputs=[run_dir], command="workbench export",
                             parameters={"onnx": not args.no_onnx}) as st:
            staged = export_run(run_dir, st.path, onnx=not args.no_onnx)
        paths = {name: st.final_path / Path(p).name for name, p in staged.items()}
    else:
        paths = export_run(run_dir, args.out, onnx=not args.no_onnx)
    for name, path in paths.items():
        print(f"{name}: {path}")
    return exit_codes.OK
