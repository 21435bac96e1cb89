"""The command line lists exactly the commands that exist and reports bad input cleanly."""

import pkgutil
import subprocess
import sys

from workbench import commands
from workbench.cli import build_parser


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
    assert out.returncode == 2 and "usage" in out.stdout


def test_light_commands_do_not_import_torch():
    """Only the command that runs builds its arguments: `--help` and `hmi --help` stay fast (no torch)."""
    code = ("import sys\nfrom workbench.cli import main\n"
            "for argv in (['--help'], ['hmi', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("NO-TORCH")
