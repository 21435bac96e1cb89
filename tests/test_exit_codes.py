"""The one table of exit codes (workbench.exit_codes): the README's copy, the CLI's use of it, --log-file."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from workbench import exit_codes
from workbench.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_table_is_the_table_of_exit_codes():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert exit_codes.markdown_table() in readme
    assert readme.count("| code | name | meaning |") == 1
    codes = [c for c, _, _ in exit_codes.TABLE]
    assert codes == sorted(set(codes)) == [0, 1, 2, 3, 4, 5, 6, 70, 130]
    assert all(getattr(exit_codes, name) == code for code, name, _ in exit_codes.TABLE)


def test_no_literal_exit_code_in_the_commands():
    """The commands return the table's names, never bare numbers."""
    for path in sorted((ROOT / "workbench" / "commands").glob("*.py")) + [ROOT / "workbench" / "cli.py"]:
        text = path.read_text(encoding="utf-8")
        bare = re.findall(r"^\s*return \d+(?: if .+ else \d+)?$", text, flags=re.M)
        assert not [b for b in bare if path.name != "_options.py"], (path, bare)


def test_usage_bad_input_and_a_bad_option_are_told_apart(tmp_path, capsys):
    assert main([]) == exit_codes.USAGE
    with pytest.raises(SystemExit) as info:
        main(["identify", "--no-such-option"])
    assert info.value.code == exit_codes.USAGE
    missing = tmp_path / "none.csv"
    assert main(["identify", str(missing), "--out", str(tmp_path / "m.json")]) == exit_codes.BAD_INPUT
    assert f"workbench identify: error: {missing}" in capsys.readouterr().err


def test_an_internal_error_exits_70_with_its_traceback_in_the_log_file(tmp_path, capsys, monkeypatch):
    from workbench.commands import convert

    def broken(args):
        raise ZeroDivisionError("a bug of the workbench")

    monkeypatch.setattr(convert, "run", broken)
    log = tmp_path / "wb.log"
    code = main(["--log-file", str(log), "convert", "x.csv", "--out", str(tmp_path / "y.csv")])
    err = capsys.readouterr().err
    assert code == exit_codes.INTERNAL
    assert err.strip().splitlines() == [f"workbench convert: internal error: ZeroDivisionError: a bug of the "
                                        f"workbench (traceback in {log}; please report it)"]
    text = log.read_text()
    assert "Traceback (most recent call last)" in text and 'raise ZeroDivisionError("a bug' in text
    code = main(["convert", "x.csv", "--out", str(tmp_path / "y.csv")])      # no --log-file: a file of its own
    crash = Path(re.search(r"traceback in (\S+);", capsys.readouterr().err).group(1))
    assert code == exit_codes.INTERNAL and "ZeroDivisionError" in crash.read_text()
    crash.unlink()


def test_sigint_exits_130(tmp_path, capsys, monkeypatch):
    from workbench.commands import convert

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(convert, "run", interrupted)
    assert main(["convert", "x.csv", "--out", str(tmp_path / "y.csv")]) == exit_codes.INTERRUPTED
    assert capsys.readouterr().err == "workbench convert: interrupted\n"


@pytest.mark.parametrize("name, option", [("wb.jsonl", ()), ("wb.log", ("--log-format", "json")),
                                          ("wb.txt", ())])
def test_log_file_plain_or_json_lines(tmp_path, name, option):
    """``--log-file`` after the command name: every message (details included), stderr at its own level."""
    log = tmp_path / name
    out = subprocess.run([sys.executable, "-m", "workbench", "convert", str(ROOT / "data" / "subject01.csv.gz"),
                          "--out", str(tmp_path / "rec.csv"), "--log-file", str(log), *option],
                         capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == exit_codes.OK, out.stderr
    lines = log.read_text(encoding="utf-8").splitlines()
    if name.endswith(".txt"):
        assert re.match(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z DEBUG workbench\[\d+\]: workbench convert: started",
                        lines[0]), lines[0]
        assert any(" INFO workbench[" in ln and "convert: wrote" in ln for ln in lines)
    else:
        rows = [json.loads(ln) for ln in lines]
        assert rows[0]["level"] == "debug" and rows[0]["message"].startswith("workbench convert: started")
        assert {"time_utc", "level", "logger", "pid", "message"} <= set(rows[0])
        assert any(r["message"].startswith("convert: wrote") and r["level"] == "info" for r in rows)
        assert rows[-1]["message"] == "workbench convert: exit code 0"
    assert "convert: wrote" in out.stderr and "started" not in out.stderr      # stderr keeps its own level


def test_a_bad_input_line_goes_to_the_log_file_too(tmp_path, capsys):
    log = tmp_path / "wb.jsonl"
    missing = tmp_path / "none.csv"
    assert main(["convert", str(missing), "--out", str(tmp_path / "x.csv"), "--log-file", str(log)]) == \
        exit_codes.BAD_INPUT
    rows = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert rows[-1]["level"] == "error" and rows[-1]["message"].startswith(f"workbench convert: error: {missing}")
    assert rows[-1]["message"].endswith("(exit code 4)")
    assert capsys.readouterr().err.startswith(f"workbench convert: error: {missing}")


def test_rl_notes_go_through_logging(tmp_path, capsys):
    """``rl.training``'s notes (no ``log`` given) reach the CLI's stderr and log file through the ``rl`` logger."""
    from rl.ppo_config import PPOConfig
    from rl.simulator import EnvConfig
    from rl.training import TrainOptions, train

    run = tmp_path / "run"
    train(4, run, config=PPOConfig(total_steps=120, num_envs=4, num_steps=30, num_minibatches=2, update_epochs=1,
                                   hidden_units=8), env_config=EnvConfig(episode_s=3.0),
                                       options=TrainOptions(progress=False))
    log = tmp_path / "wb.jsonl"
    code = main(["--log-file", str(log), "evaluate", str(run), "--episodes", "1"])
    assert code == exit_codes.OK
    from workbench.commands import _options

    _options.configure_output(0)
    _options.configure_log_file(log)
    train(4, run, resume=True,
          options=TrainOptions(progress=False))                            # the run is complete: one note
    assert f"{run}: run already complete (1 updates)" in capsys.readouterr().err
    rows = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert rows[-1]["logger"] == "rl.training" and rows[-1]["message"] == f"{run}: run already complete (1 updates)"
    _options.configure_log_file(None)


def test_a_commands_own_log_option_is_not_taken_for_log_file():
    from workbench.cli import build_parser

    argv = ["--log-file", "wb.log", "deploy", "RUN", "--robot", "tcp://127.0.0.1:1", "--log", "s.csv"]
    args = build_parser(only="deploy").parse_args(argv)
    assert args.log == "s.csv" and args.log_file == "wb.log" and args.command == "deploy"
    args = build_parser(only="deploy").parse_args(argv[2:] + ["--log-format", "json"])
    assert args.log == "s.csv" and args.log_file is None and args.log_format == "json"
