"""``workbench identify``: Procedure Step 0 for one subject (recordings -> ``MODEL.json`` and a fit plot).

Parses and dispatches only; the science is :func:`identification.subject_fit.identify`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from workbench import exit_codes
from workbench.commands import _options

HELP = "identify a subject's biofeedback and pedal sub-models from recordings (writes MODEL.json and a plot)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", metavar="REC.csv",
                        help="recording file(s): .csv or .csv.gz, MATLAB .mat, XDF .xdf (with --map); "
                             "several are fitted jointly")
    parser.add_argument("--map", default=None, metavar="MAP.toml",
                        help="column map: which source column (XDF: stream and channel) is which recording "
                             "column, and its unit (docs/identification.md, 'Lab data formats')")
    parser.add_argument("--out", default=None, metavar="MODEL.json",
                        help="model file to write (or --workspace DIR --subject ID)")
    parser.add_argument("--plot", default=None, metavar="FIG",
                        help="measured-vs-simulated plot, .png, .pdf or .svg by its suffix "
                             "(default: MODEL.png beside the model file; in a workspace only the suffix counts: "
                             "models/model-vNNN.png)")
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
    _options.add_workspace(parser, subject_help="the subject's id, written into the model (default: the "
                           "sidecars' 'subject'; required with --workspace)",
                           workspace_help="write the model (and its fit plot) into the subject's workspace as "
                           "the next version, importing the recordings; created if missing")


@_options.locks_output()
def run(args: argparse.Namespace) -> int:
    from identification.subject_fit import IdentificationOptions, identify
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
    say = _options.say(args, prefix="identify: ")
    to_workspace = _options.writes_to_workspace(args)
    out = None if to_workspace else Path(args.out)
    plot = Path(args.plot) if args.plot else (out or Path("model")).with_suffix(".png")
    fmt = None if args.no_plot else figure_format(plot)  # a wrong suffix stops before the fit
    result = identify(args.recordings, subject=args.subject, options=opts, progress=say, column_map=args.map)
    if to_workspace:
        out = _commit(args, result, opts, fmt)
    elif args.no_plot:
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
    return exit_codes.OK


def _commit(args: argparse.Namespace, result, opts, fmt: str | None) -> Path:
    """The model (and its plot) as the subject's next version; the recordings are imported beside it."""
    from workbench.workspace import commit_model, import_recordings

    ws = _options.workspace(args, create=True)
    recs = import_recordings(ws, args.recordings, command="workbench identify")
    params = {"structures": list(opts.structures), "validation_fraction": opts.validation_fraction,
              "subject_torque": opts.subject_torque, "plant_terms": list(opts.plant_terms)}
    return commit_model(ws, result, recs, parameters=params, command="workbench identify", plot_format=fmt,
                        dpi=args.dpi)
