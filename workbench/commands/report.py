"""``workbench report``: render a report (self-contained HTML, Markdown, CSV) from result files.

Two sources:

* a subject workspace (``--workspace ROOT --subject ID``): its newest model and bank and the
  newest run of each kind (or the ``--run`` directories given); the report is committed to
  ``subjects/ID/reports/report-vNNN/``;
* loose result files (``--tables tables.json`` from ``workbench reproduce``, ``--sweep
  sweep.json`` from ``workbench sweep``, ``--model``, ``--controllers``, ``--run``) into ``--out DIR``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from workbench import exit_codes
from workbench.commands import _options

HELP = "render a report (one self-contained HTML file, Markdown and CSV) from workspace or result files"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _options.add_workspace(parser, workspace_help="report the subject's newest artefacts and commit the report to "
                           "its workspace as reports/report-vNNN/")
    parser.add_argument("--model", metavar="MODEL.json", help="subject model (default: the workspace's newest)")
    parser.add_argument("--controllers", dest="bank", metavar="CONTROLLERS.json", help="controller bank (default: the workspace's newest)")
    parser.add_argument("--run", action="append", default=[], metavar="RUN",
                        help="training run directory (repeatable; default: the newest run of each kind)")
    parser.add_argument("--tables", metavar="tables.json", help="reproduced tables (workbench reproduce)")
    parser.add_argument("--sweep", metavar="sweep.json", help="sweep result (workbench sweep)")
    parser.add_argument("--title", default=None, help="report title")
    parser.add_argument("--out", default=None, help="output directory for a report outside a workspace")


@_options.locks_output(lambda args: args.out, what="report directory")
def run(args: argparse.Namespace) -> int:
    from submodels.errors import InputError
    from workbench.report_build import build_files_report, workspace_report

    if args.workspace or args.subject:
        if not (args.workspace and args.subject):
            raise InputError("--workspace DIR and --subject ID go together", column="--workspace")
        path = workspace_report(args.workspace, args.subject, model=args.model, bank=args.bank,
                                runs=args.run, tables=args.tables, sweep=args.sweep, title=args.title)
        print(path / "report.html")
        return exit_codes.OK
    if not args.out:
        raise InputError("give --workspace ROOT --subject ID, or --out DIR with result files", column="--out")
    if not any((args.model, args.bank, args.run, args.tables, args.sweep)):
        raise InputError("nothing to report: give --tables, --sweep, --model, --controllers or --run", column="--out")
    paths = build_files_report(Path(args.out), model=args.model, bank=args.bank, runs=args.run,
                               tables=args.tables, sweep=args.sweep, title=args.title)
    print(paths["html"])
    return exit_codes.OK
