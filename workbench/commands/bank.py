"""``workbench bank``: a bank of representative biofeedback sub-models across subjects or sessions.

Parses and dispatches only; the science is :func:`identification.bank.build_bank`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from workbench import exit_codes
from workbench.commands import _options

HELP = "cluster identified models (MODEL.json ...) into K representatives with weights (writes MODELBANK.json)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("models", nargs="+", metavar="MODEL.json", help="identified subject model files")
    parser.add_argument("--clusters", type=int, default=3, metavar="K", help="number of representatives (default 3)")
    parser.add_argument("--out", default=None, metavar="MODELBANK.json",
                        help="bank file to write, or --workspace DIR --subject ID")
    parser.add_argument("--seed", type=int, default=0, help="seed of the k-means restarts (default 0)")
    parser.add_argument("--plot", default=None, metavar="FIG",
                        help="also write a scatter plot of the bank, .png, .pdf or .svg by its suffix (in a "
                             "workspace only the suffix counts: models/modelbank-vNNN.png)")
    parser.add_argument("--dpi", type=float, default=90, help="resolution of the plot [dots per inch] (default 90)")
    _options.add_workspace(parser, subject_help="the id under which the bank is kept (with --workspace)",
                           workspace_help="write the bank into the subject's workspace as models/modelbank-vNNN.json")


@_options.locks_output()
def run(args: argparse.Namespace) -> int:
    from identification.bank import build_bank
    from submodels.io import atomic_path
    from submodels.subject import SubjectModel
    from workbench.report import figure_format

    fmt = figure_format(args.plot) if args.plot else None  # a wrong suffix stops before the clustering
    to_workspace = _options.writes_to_workspace(args)
    models = [SubjectModel.load(p) for p in args.models]
    labels = [m.subject for m in models]
    if len(set(labels)) < len(labels):  # several sessions of one subject: tell them apart by file
        labels = [f"{m.subject} ({Path(p).name})" for m, p in zip(models, args.models)]
    bank = build_bank(models, args.clusters, seed=args.seed, labels=labels, sources=[str(p) for p in args.models])
    if to_workspace:
        out = _commit(args, bank, models, labels, fmt)
    elif args.plot:
        with atomic_path(args.plot) as tmp:
            bank.figure(models, labels).savefig(tmp, format=fmt, dpi=args.dpi)
            out = bank.save(args.out)
    else:
        out = bank.save(args.out)
    say = _options.say(args, prefix="bank: ")
    for m, w, mem in zip(bank.models, bank.weights, bank.members):
        b = m.biofeedback
        say(f"{b.structure} gain {b.gain_n:.3g} N, delay {b.delay_s:.3g} s, weight {w:.2f} ({', '.join(mem)})")
    print(out)
    return exit_codes.OK


def _commit(args: argparse.Namespace, bank, models, labels, fmt: str | None) -> Path:
    """The bank (and its plot, ``fmt``) as ``models/modelbank-vNNN.json`` of the subject's workspace."""
    from workbench.workspace import commit_with_plot

    return commit_with_plot(_options.workspace(args, create=True), "models", "modelbank", bank.save,
                            lambda: bank.figure(models, labels), inputs=list(args.models), seed=args.seed,
                            parameters={"clusters": args.clusters}, command="workbench bank", plot_format=fmt,
                            dpi=args.dpi)
