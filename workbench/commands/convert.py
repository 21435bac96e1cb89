"""``workbench convert``: a lab's recording (XDF, MATLAB ``.mat``, a CSV with its own header) in the recording format.

Parses and dispatches only; the readers and the writer are :mod:`identification.lab_formats`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from workbench import exit_codes
from workbench.commands import _options

HELP = "convert a recording (.xdf, .mat, or a CSV with a foreign header, through --map) to the recording format"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC", help="the recording: .xdf/.xdfz, .mat, .csv or .csv.gz")
    parser.add_argument("--map", default=None, metavar="MAP.toml",
                        help="column map: which source column (XDF: stream and channel) is which recording column, "
                             "and its unit (needed for XDF; docs/identification.md, 'Lab data formats')")
    parser.add_argument("--out", required=True, metavar="OUT.csv",
                        help="the file to write: .csv or .csv.gz (the recording format) or .mat (the default "
                             "variable map); the sidecar OUT.json is written beside it")


def run(args: argparse.Namespace) -> int:
    from identification.lab_formats import read_recording, save_recording
    from identification.recording import sidecar_path
    from submodels.errors import InputError

    say = _options.say(args, prefix="convert: ")
    src, out = Path(args.recording), Path(args.out)
    if src.resolve() == out.resolve():
        raise InputError("the output would replace the input; choose another --out", path=out, column="--out")
    rec = read_recording(src, args.map)
    say(f"read {rec.path}: {rec.n_samples} samples at {1 / rec.dt_s:.4g} Hz")
    save_recording(rec, out)
    say(f"wrote {out} and {sidecar_path(out)}")
    print(out)
    return exit_codes.OK
