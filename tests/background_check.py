"""The packaging check (``scripts/ci_packaging.sh``) as a background job of the test session.

It builds the wheel and installs it into three fresh virtual environments: minutes of pip and of
subprocesses that mostly wait on the disk. Started when collection ends (``conftest.py``), it runs
beside the rest of the suite; :func:`tests.test_packaging.test_wheel_installs`, moved to the end of
the session, waits for it and checks its result. Run alone, the test starts it itself.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "ci_packaging.sh"
NODE = "tests/test_packaging.py::test_wheel_installs"


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


class BackgroundCheck:
    """One run of :data:`SCRIPT` in a temporary directory of its own, its output in files there."""

    def __init__(self) -> None:
        self.work = Path(tempfile.mkdtemp(prefix="dammrl-ci-packaging-"))
        self._out = open(self.work / "stdout.txt", "w+")
        self._err = open(self.work / "stderr.txt", "w+")
        env = dict(os.environ, PYTHON=sys.executable, DAMMRL_CACHE_DIR=str(self.work / "cache"))
        self.proc = subprocess.Popen(["bash", str(SCRIPT), str(self.work / "ci")], cwd=self.work, env=env,
                                     stdout=self._out, stderr=self._err, start_new_session=True)

    def result(self, timeout_s: float) -> Result:
        """Wait for the script (killing it after ``timeout_s``); its exit status and output."""
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, 9)
            self.proc.wait()
            code = -9
        outs = []
        for f in (self._out, self._err):
            f.seek(0)
            outs.append(f.read())
            f.close()
        return Result(code, *outs)

    def cleanup(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, 9)
            self.proc.wait()
        for f in (self._out, self._err):
            if not f.closed:
                f.close()
        shutil.rmtree(self.work, ignore_errors=True)


_running: BackgroundCheck | None = None


def start(items) -> None:
    """Start the check if the session collected its test (and move that test last)."""
    global _running
    mine = [i for i in items if i.nodeid == NODE]
    if not mine or _running is not None:
        return
    items.remove(mine[0])
    items.append(mine[0])
    _running = BackgroundCheck()


def take() -> BackgroundCheck:
    """The running check (started now if the session did not start it)."""
    global _running
    check, _running = _running or BackgroundCheck(), None
    return check


def stop() -> None:
    """End of session: a check nobody waited for (the test deselected or the session interrupted) is killed."""
    global _running
    if _running is not None:
        _running.cleanup()
        _running = None
