"""``workbench identify``: Procedure Step 0 for one subject (recordings -> ``MODEL.json`` and a fit plot).

Parses and dispatches only; the science is :func:`identification.identify.identify`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "identify a subject's biofeedback and pedal sub-models from recordings (writes MODEL.json and a plot)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", metavar="REC.csv",
                        help="recording CSV file(s) (.csv or .csv.gz); several are fitted jointly")
    parser.add_argument("--subject", default=None, help="subject identifier (default: the sidecars' 'subject')")
    parser.add_argument("--out", required=True, metavar="MODEL.json", help="model file to write")
    parser.add_argument("--plot", default=None, metavar="FIG",
                        help="measured-vs-simulated plot, .png, .pdf or .svg by its suffix "
                             "(default: MODEL.png beside the model file)")
    parser.add_argument("--dpi", type=float, default=90, help="resolution of the plot [dots per inch] (default 90)")
    parser.add_argument("--no-plot", action="store_true", help="do not write the plot")
    parser.add_argument("--structures", default="fopdt,sopdt",
                        help="biofeedback structures to try, comma separated (default fopdt,sopdt)")
    parser.add_argument("--validation-fraction", type=float, default=0.3,
                        help="held-out tail of every experiment for the validation fit (default 0.3)")
    parser.add_argument("--plant-terms", default="", metavar="TERMS",
                        help="nonlinear plant terms to fit as well, comma separated: coulomb, gravity "
                             "(default none: a drive that compensates them)")
    parser.add_argument("--no-subject-torque", action="store_true",
                        help="fit the plant from the motor torque alone (default: motor + lever arm x dp)")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def run(args: argparse.Namespace) -> int:
    from identification.identify import IdentificationOptions, identify
    from submodels.errors import InputError
    from submodels.io import atomic_path
    from workbench.report import figure_format

    structures = tuple(s.strip() for s in args.structures.split(",") if s.strip())
    known = ("fopdt", "sopdt")
    for s in structures:
        if s not in known:
            raise InputError(f"unknown structure {s!r} (expected some of {list(known)})", column="--structures")
    if not structures:
        raise InputError("no structure given", column="--structures")
    from identification.plant_fit import TERMS

    terms = tuple(t.strip() for t in args.plant_terms.split(",") if t.strip())
    for t in terms:
        if t not in TERMS:
            raise InputError(f"unknown plant term {t!r} (expected some of {sorted(TERMS)})", column="--plant-terms")
    opts = IdentificationOptions(structures=structures, validation_fraction=args.validation_fraction,
                                 subject_torque=not args.no_subject_torque, plant_terms=terms)
    say = (lambda msg: None) if args.quiet else (lambda msg: print(f"identify: {msg}", file=sys.stderr, flush=True))
    out = Path(args.out)
    plot = Path(args.plot) if args.plot else out.with_suffix(".png")
    fmt = None if args.no_plot else figure_format(plot)  # a wrong suffix stops before the fit
    result = identify(args.recordings, subject=args.subject, options=opts, progress=say)
    if args.no_plot:
        result.save(out)
    else:
        # Both files appear together or not at all: the plot is rendered to a temporary file,
        # the model written atomically, then the plot renamed into place.
        with atomic_path(plot) as tmp:
            result.figure().savefig(tmp, format=fmt, dpi=args.dpi)
            result.save(out)
        say(f"wrote {plot}")
    say(f"wrote {out}")
    print(out)
    return 0
