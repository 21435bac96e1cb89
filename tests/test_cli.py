"""The command line lists exactly the commands that exist and reports bad input cleanly."""

import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

from submodels.subject import SubjectModel
from workbench import commands
from workbench.cli import build_parser, main
from workbench.workspace import SubjectWorkspace
from workbench import exit_codes

DATA = Path(__file__).resolve().parent.parent / "data"


def test_help_lists_every_command_module():
    expected = {m.name.replace("_", "-") for m in pkgutil.iter_modules(commands.__path__)
                if not m.name.startswith("_")}
    out = subprocess.run([sys.executable, "-m", "workbench", "--help"], capture_output=True, text=True, check=True)
    for name in expected:
        assert name in out.stdout
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert set(sub.choices) == expected


def test_no_command_prints_help_and_fails():
    out = subprocess.run([sys.executable, "-m", "workbench"], capture_output=True, text=True)
    assert out.returncode == exit_codes.USAGE and "usage" in out.stdout


def test_light_commands_do_not_import_torch():
    """Only the command that runs builds its arguments: `--help` and `hmi --help` stay fast (no torch)."""
    code = ("import sys\nfrom workbench.cli import main\n"
            "for argv in (['--help'], ['hmi', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("NO-TORCH")


# ---------------------------------------------------------------------------------------------
# One name per idea (issue 17): shared options, global -q/-v, subject workspaces
# ---------------------------------------------------------------------------------------------
#: Commands that make or read a subject artefact: all take --workspace DIR --subject ID.
ARTEFACT_COMMANDS = ("identify", "design", "bank", "filter", "train", "evaluate", "export", "deploy", "redesign",
                     "report")


def _subparsers(parser):
    return next(a for a in parser._actions if a.dest == "command").choices


def _options_of(parser) -> dict:
    return {s: a for a in parser._actions for s in a.option_strings}


def test_every_command_spells_shared_options_the_same_way():
    import argparse

    for name, p in _subparsers(build_parser()).items():
        opts = _options_of(p)
        assert opts["-q"] is opts["--quiet"] and opts["-v"] is opts["--verbose"], name      # global, after the name
        assert "--no-progress" not in opts or isinstance(opts["--progress"], argparse.BooleanOptionalAction), name
        if "--progress" in opts:
            assert isinstance(opts["--progress"], argparse.BooleanOptionalAction) and opts["--progress"].default is None
        if "--processes" in opts:                               # the old name: hidden, same destination
            assert opts["--processes"].help == argparse.SUPPRESS and opts["--processes"].dest == "workers"
        if "--workers" in opts:
            assert opts["--workers"].type is int and opts["--workers"].dest == "workers"
        if "--subject" in opts:
            assert "id" in opts["--subject"].help, (name, opts["--subject"].help)
    subs = _subparsers(build_parser())
    for name in ARTEFACT_COMMANDS:
        opts = _options_of(subs[name])
        assert "--workspace" in opts and "--subject" in opts, name
    for name in ("train", "reproduce", "demo"):
        assert "--progress" in _options_of(subs[name]), name
    for name in ("reproduce", "demo", "sweep"):
        assert "--workers" in _options_of(subs[name]), name


def test_quiet_and_verbose_before_or_after_the_command(tmp_path, capsys):
    rec = str(DATA / "subject01.csv.gz")
    for argv in (["-q", "identify", rec, "--out", str(tmp_path / "a.json")],
                 ["identify", rec, "--out", str(tmp_path / "b.json"), "--quiet"]):
        assert main(argv) == 0
        out = capsys.readouterr()
        assert out.err == "" and out.out.strip().endswith(".json")                    # the result only
    assert main(["identify", rec, "--out", str(tmp_path / "c.json"), "--no-plot"]) == 0
    normal = capsys.readouterr().err
    assert "identify: chosen structure" in normal and "wrote" in normal
    with pytest.raises(SystemExit):
        main(["-q", "identify", rec, "--out", str(tmp_path / "d.json"), "-v"])
    assert "not both" in capsys.readouterr().err


def test_deprecated_spellings_still_work_and_warn(capsys):
    args = build_parser(only="reproduce").parse_args(["reproduce", "--out", "x", "--processes", "1"])
    assert args.workers == 1
    assert "--processes is deprecated; use --workers" in capsys.readouterr().err
    args = build_parser(only="demo").parse_args(["demo", "--out", "elsewhere"])
    assert args.workspace == "elsewhere" and "--out is deprecated; use --workspace" in capsys.readouterr().err
    args = build_parser(only="train").parse_args(["train", "--setting", "2", "--out", "r", "--no-progress"])
    assert args.progress is False


def test_commands_write_into_a_subject_workspace_created_on_first_write(tmp_path, capsys):
    root = tmp_path / "ws"
    ws_args = ["--workspace", str(root), "--subject", "s01"]
    rec = DATA / "subject01.csv.gz"
    # before anything is written, a reader says there is no workspace and how to make one
    assert main(["filter", str(rec), *ws_args]) == exit_codes.BAD_INPUT
    err = capsys.readouterr().err
    assert "no subject workspace here" in err and f"workbench identify REC.csv --workspace {root} --subject s01" in err
    assert main(["identify", str(rec), *ws_args, "-q"]) == 0
    model = Path(capsys.readouterr().out.strip())
    assert model == root / "subjects" / "s01" / "models" / "model-v001.json" and model.with_suffix(".png").is_file()
    ws = SubjectWorkspace(root, "s01", create=False)
    assert [a.path for a in ws.artifacts("recordings")] == ["recordings/rec-v001.csv.gz", "recordings/rec-v001.json"]
    assert ws.artifact(model).inputs[0]["path"] == "recordings/rec-v001.csv.gz"
    assert SubjectModel.load(model).subject == "s01"
    # the reader now takes the subject's newest model; its output is the next version
    assert main(["filter", str(rec), *ws_args, "--pressure-offset-std", "2"]) == 0
    est = Path(capsys.readouterr().out.strip())
    assert est.name == "estimates-v001.csv"
    assert {i["path"] for i in ws.artifact(est).inputs} == {ws.relative(rec), "models/model-v001.json"}
    header = est.read_text().splitlines()[0]
    assert header.startswith("time_s,angle_deg,velocity_deg_s,human_torque_nm")
    assert main(["bank", str(model), str(model), "--clusters", "1", *ws_args, "--plot", "b.svg", "-q"]) == 0
    bank = Path(capsys.readouterr().out.strip())
    assert bank.name == "modelbank-v001.json" and bank.with_suffix(".svg").read_text().lstrip().startswith("<")
    assert ws.latest("models", "model", ".json") == model                  # a model bank is not "the model"
    assert ws.verify() == []
    # one place for the result: --out and --workspace together, or --workspace alone, are errors
    assert main(["filter", str(rec), *ws_args, "--out", str(tmp_path / "e.csv")]) == exit_codes.BAD_INPUT
    assert "give --out or --workspace, not both" in capsys.readouterr().err
    assert main(["identify", str(rec), "--workspace", str(root)]) == exit_codes.BAD_INPUT
    assert "--workspace needs --subject ID" in capsys.readouterr().err
    assert main(["identify", str(rec), "--workspace", str(root), "--subject", "../x"]) == exit_codes.BAD_INPUT
    assert "invalid subject id" in capsys.readouterr().err and not (root / "x").exists()
