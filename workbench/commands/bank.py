"""``workbench bank``: a bank of representative biofeedback sub-models across subjects or sessions.

Parses and dispatches only; the science is :func:`identification.bank.build_bank`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "cluster identified models (MODEL.json ...) into K representatives with weights (writes MODELBANK.json)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("models", nargs="+", metavar="MODEL.json", help="identified subject model files")
    parser.add_argument("--clusters", type=int, default=3, metavar="K", help="number of representatives (default 3)")
    parser.add_argument("--out", required=True, metavar="MODELBANK.json", help="bank file to write")
    parser.add_argument("--seed", type=int, default=0, help="seed of the k-means restarts (default 0)")
    parser.add_argument("--plot", default=None, metavar="FIG",
                        help="also write a scatter plot of the bank, .png, .pdf or .svg by its suffix")
    parser.add_argument("--dpi", type=float, default=90, help="resolution of the plot [dots per inch] (default 90)")
    parser.add_argument("--quiet", action="store_true", help="no summary output")


def run(args: argparse.Namespace) -> int:
    from identification.bank import build_bank
    from submodels.io import atomic_path
    from submodels.subject import SubjectModel
    from workbench.report import figure_format

    fmt = figure_format(args.plot) if args.plot else None  # a wrong suffix stops before the clustering
    models = [SubjectModel.load(p) for p in args.models]
    labels = [m.subject for m in models]
    if len(set(labels)) < len(labels):  # several sessions of one subject: tell them apart by file
        labels = [f"{m.subject} ({Path(p).name})" for m, p in zip(models, args.models)]
    bank = build_bank(models, args.clusters, seed=args.seed, labels=labels, sources=[str(p) for p in args.models])
    out = Path(args.out)
    if args.plot:
        with atomic_path(args.plot) as tmp:
            bank.figure(models, labels).savefig(tmp, format=fmt, dpi=args.dpi)
            bank.save(out)
    else:
        bank.save(out)
    if not args.quiet:
        for m, w, mem in zip(bank.models, bank.weights, bank.members):
            b = m.biofeedback
            print(f"bank: {b.structure} gain {b.gain_n:.3g} N, delay {b.delay_s:.3g} s, weight {w:.2f} "
                  f"({', '.join(mem)})", file=sys.stderr)
    print(out)
    return 0
