"""``workbench export-model``: a subject model, model bank or controller bank for MATLAB/Simulink (``.mat``) or JSON.

Parses and dispatches only; the variables are :mod:`identification.model_export`'s.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from workbench import exit_codes
from workbench.commands import _options

HELP = ("export a subject model, model bank or controller bank for MATLAB/Simulink: transfer functions, gains, "
        "delays, PID banks, sample time (.mat or JSON)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", metavar="MODEL.json",
                        help="subject model (dammrl.submodels/1), model bank (dammrl.model-bank/1) or controller "
                             "bank (dammrl.controller-bank/1, from workbench design)")
    parser.add_argument("--format", choices=("mat", "json"), default=None,
                        help="mat (MATLAB v5 variables) or json (the same names); default: by the suffix of --out, "
                             "else mat")
    parser.add_argument("--out", default=None, metavar="FILE",
                        help="the file to write (default: MODEL.mat or MODEL.export.json beside the input)")
    parser.add_argument("--sample-time", type=float, default=None, metavar="S",
                        help="sample time of the discrete transfer functions [s] (default 0.001, the 1 kHz servo "
                             "loop)")


def run(args: argparse.Namespace) -> int:
    from identification.model_export import DEFAULT_SAMPLE_TIME_S, export_model

    src = Path(args.model)
    if args.out is not None:
        out = Path(args.out)
        fmt = args.format or ("json" if out.suffix.lower() == ".json" else "mat")
    else:
        fmt = args.format or "mat"
        out = src.with_suffix(".mat") if fmt == "mat" else src.with_suffix(".export.json")
    sample_time = DEFAULT_SAMPLE_TIME_S if args.sample_time is None else args.sample_time
    export_model(src, out, fmt=fmt, sample_time_s=sample_time)
    _options.say(args, prefix="export-model: ")(f"wrote {out} ({fmt}, sample time {sample_time:g} s)")
    print(out)
    return exit_codes.OK
