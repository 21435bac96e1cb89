"""One writer per directory: the lock of :mod:`submodels.locking` and every command that writes a directory.

A second writer of a training run, a reproduce/study/sweep output, a report directory or a subject
workspace stops at once with exit code BUSY and a message naming the directory and the holder;
a SIGKILLed holder leaves no lock that stops the next writer. Every wait is for a condition.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from submodels.errors import BusyError
from submodels.locking import LOCK_NAME, holds, lock_directory, read_holder
from workbench import exit_codes
from workbench.cli import main

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
DEADLINE_S = 120.0
#: A training budget that no test lets finish (the holder is killed), and one that ends in seconds.
TINY = ["--num-envs", "4", "--num-steps", "30", "--num-minibatches", "2", "--update-epochs", "1",
        "--hidden-units", "8", "--env", "episode_s=3", "--no-progress"]
ENDLESS = ["--steps", "100000000", "--checkpoint-every", "100000", *TINY]
SHORT = ["--steps", "240", *TINY]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def workbench(*argv: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "workbench", *argv], capture_output=True, text=True, env=_env(),
                          timeout=600, **kwargs)


def start_workbench(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "workbench", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env())


def wait_for(condition, what: str, proc: subprocess.Popen | None = None, deadline_s: float = DEADLINE_S):
    """Poll ``condition()`` until true (its value); fails when ``proc`` ended first or at the deadline."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"{what}: the process ended first (exit {proc.returncode}): {err[-2000:]}")
        time.sleep(0.05)
    pytest.fail(f"{what}: not within {deadline_s} s")


def kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL


def held_by(directory: Path, pid: int):
    return lambda: read_holder(directory).get("pid") == pid


# ---------------------------------------------------------------------------------------------
# The mechanism
# ---------------------------------------------------------------------------------------------
def test_a_held_directory_refuses_a_second_process_and_names_the_holder(tmp_path):
    d = tmp_path / "run"
    code = ("import sys\nfrom submodels.errors import BusyError\nfrom submodels.locking import lock_directory\n"
            "try:\n    with lock_directory(sys.argv[1], what='training run'):\n        print('locked')\n"
            "except BusyError as exc:\n    print(exc)\n")
    with lock_directory(d, what="training run"):
        holder = read_holder(d)
        assert holder["pid"] == os.getpid() and holder["started_utc"].endswith("Z") and holder["command"]
        out = subprocess.run([sys.executable, "-c", code, str(d)], capture_output=True, text=True, env=_env(),
                             check=True, timeout=120).stdout
        assert out.startswith(f"{d}: this training run is being written by process {os.getpid()} (")
        assert f"since {holder['started_utc']}" in out
    assert not (d / LOCK_NAME).exists()                                  # released: the file is gone
    out = subprocess.run([sys.executable, "-c", code, str(d)], capture_output=True, text=True, env=_env(),
                         check=True, timeout=120).stdout
    assert out == "locked\n"


def test_the_lock_is_reentrant_in_a_thread_and_exclusive_between_threads(tmp_path):
    d = tmp_path / "out"
    with lock_directory(d):
        with lock_directory(d):                        # a study calling reproduce on its own output
            assert holds(d)
        assert holds(d) and (d / LOCK_NAME).exists()    # the outer hold is still there
        errors = []
        t = threading.Thread(target=lambda: errors.append(_try_lock(d)))
        t.start()
        t.join()
        assert isinstance(errors[0], BusyError) and "another thread" in str(errors[0])
    assert not holds(d) and not (d / LOCK_NAME).exists()


def _try_lock(d):
    try:
        with lock_directory(d):
            return None
    except BusyError as exc:
        return exc


def test_a_waiting_writer_gets_the_lock_when_the_holder_lets_go(tmp_path):
    d = tmp_path / "ws"
    got, release = threading.Event(), threading.Event()

    def waiter():
        with lock_directory(d, wait=True):
            got.set()

    with lock_directory(d, wait=True):
        t = threading.Thread(target=waiter)
        t.start()
        assert not got.wait(0.2)                       # held: the waiter cannot have it (a bound, not a timing)
        release.set()
    assert got.wait(DEADLINE_S)
    t.join()


def test_a_lock_that_created_its_directories_removes_them_when_nothing_was_written(tmp_path):
    d = tmp_path / "new" / "run"
    with lock_directory(d):
        assert d.is_dir()
    assert not (tmp_path / "new").exists() and tmp_path.is_dir()       # every directory it made, only those
    with lock_directory(d):
        (d / "run.json").write_text("{}")
    assert (d / "run.json").is_file() and not (d / LOCK_NAME).exists()


def test_sigkill_of_the_holder_leaves_no_lock_that_stops_the_next_writer(tmp_path):
    d = tmp_path / "run"
    code = ("import sys, time\nfrom submodels.locking import lock_directory\n"
            "with lock_directory(sys.argv[1]):\n    print('locked', flush=True)\n    time.sleep(3600)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(d)], stdout=subprocess.PIPE, text=True, env=_env())
    assert proc.stdout.readline() == "locked\n"
    with pytest.raises(BusyError, match=f"process {proc.pid} "):
        with lock_directory(d):
            pass
    kill(proc)
    assert read_holder(d)["pid"] == proc.pid                 # the dead holder's file is still there ...
    with lock_directory(d):                                  # ... and stops nobody
        assert read_holder(d)["pid"] == os.getpid()


def test_busy_error_pickles_through_a_worker_pool():
    exc = BusyError("/x/run", "training run", {"pid": 7, "command": "workbench train", "started_utc": "T"})
    back = pickle.loads(pickle.dumps(exc))
    assert str(back) == str(exc) and back.holder == exc.holder and back.directory == "/x/run"


# ---------------------------------------------------------------------------------------------
# Every command that writes a directory holds its lock (a held directory: BUSY before any work)
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, locked", [
    (["train", "--setting", "4", "--out", "{d}", *SHORT], "{d}"),
    (["train", "--setting", "4", "--workspace", "{d}", "--subject", "s1", *SHORT], "{d}/subjects/s1"),
    (["reproduce", "--out", "{d}", "--steps", "120", "--seeds", "1"], "{d}"),
    (["study", "--out", "{d}", "--steps", "120"], "{d}"),
    (["sweep", "--out", "{d}", "--settings", "2", "--seeds", "1"], "{d}"),
    (["report", "--out", "{d}", "--tables", "{d}/tables.json"], "{d}"),
    (["identify", str(DATA / "subject01.csv.gz"), "--workspace", "{d}", "--subject", "s1"], "{d}/subjects/s1"),
    (["design", "--workspace", "{d}", "--subject", "s1"], "{d}/subjects/s1"),
    (["demo", "--workspace", "{d}", "--subject", "subject01"], "{d}/subjects/subject01"),
    (["report", "--workspace", "{d}", "--subject", "s1"], "{d}/subjects/s1"),
])
def test_every_writer_of_a_held_directory_stops_at_once_with_busy(tmp_path, argv, locked):
    d = tmp_path / "d"
    target = Path(locked.format(d=d))
    with lock_directory(target, what="test holder"):
        before = sorted(p.name for p in target.iterdir())
        out = workbench(*[a.format(d=d) for a in argv])
        assert out.returncode == exit_codes.BUSY, out.stderr
        assert f"{target}: this " in out.stderr and f"process {os.getpid()} (" in out.stderr, out.stderr
        assert sorted(p.name for p in target.iterdir()) == before      # it wrote nothing


def test_readers_need_no_lock(tmp_path):
    """``report`` of loose files reads a run directory while a writer holds it."""
    from rl.ppo_config import PPOConfig
    from rl.simulator import EnvConfig
    from rl.training import TrainOptions, train

    run = tmp_path / "run"
    train(4, run, config=PPOConfig(total_steps=120, num_envs=4, num_steps=30, num_minibatches=2, update_epochs=1,
                                   hidden_units=8), env_config=EnvConfig(episode_s=3.0),
                                       options=TrainOptions(progress=False))
    with lock_directory(run, what="training run"):
        assert main(["report", "--run", str(run), "--out", str(tmp_path / "rep")]) == exit_codes.OK
    assert (tmp_path / "rep" / "report.html").is_file()


# ---------------------------------------------------------------------------------------------
# Two real writers at once, then SIGKILL of the holder and a new writer
# ---------------------------------------------------------------------------------------------
def test_two_trainings_into_one_run_directory(tmp_path):
    run = tmp_path / "R"
    first = start_workbench("train", "--setting", "4", "--out", str(run), *ENDLESS)
    try:
        wait_for(held_by(run, first.pid), "the first training holds R", first)
        wait_for(lambda: (run / "metrics.jsonl").is_file() and (run / "metrics.jsonl").read_text().count("\n") >= 1,
                 "the first training logged an update", first)
        second = workbench("train", "--setting", "8", "--seed", "5", "--out", str(run), *SHORT)
        assert second.returncode == exit_codes.BUSY, second.stderr
        assert f"{run}: this training run is being written by process {first.pid} (" in second.stderr
        assert "train --setting 4" in second.stderr                          # the holder's command line
        assert json.loads((run / "run.json").read_text())["setting"]["number"] == 4
    finally:
        kill(first)
    assert read_holder(run)["pid"] == first.pid                             # a dead holder's file ...
    third = workbench("train", "--setting", "8", "--seed", "5", "--out", str(run), *SHORT)
    assert third.returncode == exit_codes.OK, third.stderr                   # ... stops nobody
    data = json.loads((run / "run.json").read_text())
    assert data["setting"]["number"] == 8 and data["status"] == "complete"
    assert [json.loads(line)["update"] for line in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    assert not (run / LOCK_NAME).exists()


def _workspace_with_a_model(root: Path, *subjects: str) -> None:
    from submodels.subject import SubjectModel
    from workbench.workspace import SubjectWorkspace

    model = SubjectModel().save(root.parent / "model.json")
    for s in subjects:
        SubjectWorkspace(root, s).add_file(model, "models", "model")


def test_two_commands_into_one_subject_workspace(tmp_path):
    ws = tmp_path / "W"
    subject_dir = ws / "subjects" / "s1"
    _workspace_with_a_model(ws, "s1", "s2")
    first = start_workbench("train", "--setting", "4", "--workspace", str(ws), "--subject", "s1", *ENDLESS)
    try:
        wait_for(held_by(subject_dir, first.pid), "the training holds the workspace", first)
        second = workbench("identify", str(DATA / "subject01.csv.gz"), "--workspace", str(ws), "--subject", "s1")
        assert second.returncode == exit_codes.BUSY, second.stderr
        assert f"{subject_dir}: this subject workspace is being written by process {first.pid}" in second.stderr
        other = workbench("train", "--setting", "4", "--workspace", str(ws), "--subject", "s2", *SHORT)
        assert other.returncode == exit_codes.OK, other.stderr          # another subject: another lock
    finally:
        kill(first)
    third = workbench("train", "--setting", "4", "--workspace", str(ws), "--subject", "s1", *SHORT)
    assert third.returncode == exit_codes.OK, third.stderr
    manifest = json.loads((subject_dir / "manifest.json").read_text())
    assert [a["path"] for a in manifest["artifacts"]] == ["models/model-v001.json", "runs/run-s4-v001"]  # not the killed run
    assert not (subject_dir / LOCK_NAME).exists()


def test_two_reproductions_into_one_output(tmp_path):
    out = tmp_path / "O"
    first = start_workbench("reproduce", "--out", str(out), "--steps", "100000000", "--seeds", "1",
                            "--settings", "2,4,6,8", "--workers", "1", "--no-progress")
    try:
        wait_for(held_by(out, first.pid), "the first reproduction holds O", first)
        second = workbench("reproduce", "--out", str(out), "--steps", "120", "--seeds", "1", "--workers", "1")
        assert second.returncode == exit_codes.BUSY, second.stderr
        assert f"{out}: this reproduction output is being written by process {first.pid}" in second.stderr
        wait_for(held_by(out / "runs" / "seed0" / "setting2", first.pid), "the first run is being trained", first)
    finally:
        kill(first)
    with lock_directory(out):                               # the killed holder stops no new writer
        pass


def test_a_file_where_the_directory_should_be_is_bad_input(tmp_path, capsys):
    f = tmp_path / "run"
    f.write_text("not a run")
    assert main(["reproduce", "--out", str(f), "--steps", "120"]) == exit_codes.BAD_INPUT
    assert f"{f}: is not a directory (the reproduction output must be one)" in capsys.readouterr().err
    assert f.read_text() == "not a run"
