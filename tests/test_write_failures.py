"""A refused write (disk full, quota, file size limit, read-only, failed fsync) is one named error.

Every writer raises :class:`submodels.errors.WriteFailure` (the file, the bytes needed when known,
the free space), the CLI exits with WRITE_FAILED, nothing half-written is left, and the command
carries on once there is space. The full disk is ``RLIMIT_FSIZE`` in a subprocess (a write past
the limit fails with EFBIG, which the writers treat like ENOSPC; Python ignores SIGXFSZ), and,
where this machine lets the test mount one, a small tmpfs (a real ENOSPC).
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from submodels.errors import WriteFailure
from submodels.io import atomic_open, write_bytes_atomic, write_json_atomic
from workbench import exit_codes

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _file_size_limit(limit_bytes: int):
    def preexec() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)     # write() past the limit returns EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return preexec


def workbench(*argv: str, limit_bytes: int | None = None) -> subprocess.CompletedProcess:
    """``python -m workbench ARGV``, every file it writes limited to ``limit_bytes``."""
    return subprocess.run([sys.executable, "-m", "workbench", *argv], capture_output=True, text=True, env=_env(),
                          timeout=900, preexec_fn=None if limit_bytes is None else _file_size_limit(limit_bytes))


def leftovers(directory: Path) -> list[str]:
    """Temporary files of the atomic writers anywhere under ``directory`` (none may be left)."""
    return sorted(str(p) for p in directory.rglob("*.tmp")) + sorted(str(p) for p in directory.rglob(".staging/*"))


# ---------------------------------------------------------------------------------------------
# The atomic writers
# ---------------------------------------------------------------------------------------------
def test_a_write_past_the_file_size_limit_is_a_write_failure_and_keeps_the_old_file(tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"old")
    code = ("import sys\nfrom submodels.io import write_bytes_atomic\nfrom submodels.errors import WriteFailure\n"
            "try:\n    write_bytes_atomic(sys.argv[1], b'x' * 200_000)\n"
            "except WriteFailure as exc:\n    print(exc.errno, exc.needed_bytes, exc.free_bytes is not None)\n"
            "    print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, env=_env(),
                         check=True, timeout=120, preexec_fn=_file_size_limit(100_000)).stdout.splitlines()
    assert out[0] == f"{errno.EFBIG} 200000 True"
    assert out[1].startswith(f"cannot write {path}: file too large (the file size limit, RLIMIT_FSIZE) (EFBIG); "
                             "needed 195 KiB; ")
    assert out[1].endswith("free; nothing half-written was left; free space (or fix the permission) and run it again")
    assert path.read_bytes() == b"old" and leftovers(tmp_path) == []


def test_a_failed_fsync_is_a_write_failure_and_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "run.json"
    write_json_atomic(path, {"version": 1})

    def failing_fsync(fd):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(WriteFailure, match=r"run\.json \(fsync failed\): Input/output error \(EIO\)") as info:
        write_json_atomic(path, {"version": 2})
    assert info.value.errno == errno.EIO and isinstance(info.value, OSError)
    assert json.loads(path.read_text()) == {"version": 1} and leftovers(tmp_path) == []


@pytest.mark.parametrize("code", [errno.EACCES, errno.EROFS, errno.EDQUOT, errno.ENOSPC])
def test_every_refused_write_is_named_and_other_errors_pass(tmp_path, monkeypatch, code):
    def refusing_replace(src, dst):
        raise OSError(code, os.strerror(code), str(dst))

    monkeypatch.setattr(os, "replace", refusing_replace)
    with pytest.raises(WriteFailure, match=f"cannot write {tmp_path / 'a.txt'}: .*\\({errno.errorcode[code]}\\)"):
        with atomic_open(tmp_path / "a.txt") as fh:
            fh.write("text")
    assert leftovers(tmp_path) == [] and not (tmp_path / "a.txt").exists()
    with pytest.raises(FileNotFoundError):                     # not a refused write: unchanged
        with atomic_open(tmp_path / "b.txt") as fh:
            open(tmp_path / "missing" / "input.csv")
    assert WriteFailure.from_os_error(KeyError("x"), tmp_path) is None


def test_write_failure_pickles_through_a_worker_pool(tmp_path):
    exc = WriteFailure(tmp_path / "c.pt", errno.ENOSPC, 233_344, 1024, None)
    back = pickle.loads(pickle.dumps(exc))
    assert str(back) == str(exc) and back.needed_bytes == 233_344 and back.errno == errno.ENOSPC
    assert "needed 228 KiB; 1 KiB free" in str(back)


@pytest.fixture
def small_tmpfs(tmp_path):
    """A 600 KiB tmpfs (root and a kernel that allows the mount; skipped otherwise)."""
    mount = tmp_path / "small"
    mount.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=True)


def test_a_full_disk_is_named_with_the_space_needed_and_free(small_tmpfs):
    first = write_bytes_atomic(small_tmpfs / "a.bin", b"a" * 400_000)
    with pytest.raises(WriteFailure) as info:
        write_bytes_atomic(small_tmpfs / "b.bin", b"b" * 400_000)
    exc = info.value
    assert exc.errno == errno.ENOSPC and exc.needed_bytes == 400_000
    assert exc.free_bytes == shutil.disk_usage(small_tmpfs).free < 400_000
    assert f"cannot write {small_tmpfs / 'b.bin'}: No space left on device (ENOSPC); needed 391 KiB;" in str(exc)
    assert sorted(p.name for p in small_tmpfs.iterdir()) == ["a.bin"] and first.stat().st_size == 400_000
    first.unlink()                                             # space freed: the same write succeeds
    assert write_bytes_atomic(small_tmpfs / "b.bin", b"b" * 400_000).stat().st_size == 400_000


# ---------------------------------------------------------------------------------------------
# The commands: train (and --resume once there is space), reproduce, study, identify, report
# ---------------------------------------------------------------------------------------------
def _tiny():
    from rl.ppo_config import PPOConfig
    from rl.simulator import EnvConfig

    return (PPOConfig(total_steps=3 * 4 * 30, num_envs=4, num_steps=30, num_minibatches=2, update_epochs=1,
                      hidden_units=8), EnvConfig(episode_s=3.0))


def test_train_on_a_full_disk_fails_named_and_resumes_once_there_is_space(tmp_path):
    from rl.training import TrainOptions, train

    cfg, env = _tiny()
    whole = train(4, tmp_path / "whole", config=cfg, env_config=env, seed=2,
                  options=TrainOptions(progress=False, checkpoint_every=1))
    run = tmp_path / "R"
    train(4, run, config=cfg, env_config=env, seed=2,
          options=TrainOptions(progress=False, checkpoint_every=1, max_updates=1))
    checkpoint = (run / "checkpoint.pt").read_bytes()
    run_json = (run / "run.json").read_text()
    failed = workbench("train", "--resume", "--out", str(run), "--checkpoint-every", "1", "--no-progress",
                       limit_bytes=len(checkpoint) - 1)
    assert failed.returncode == exit_codes.WRITE_FAILED, failed.stderr
    assert f"workbench train: error: cannot write {run / 'checkpoint.pt'}: file too large" in failed.stderr
    assert f"needed {len(checkpoint) / 1024:.0f} KiB" in failed.stderr and "Traceback" not in failed.stderr
    assert (run / "checkpoint.pt").read_bytes() == checkpoint and (run / "run.json").read_text() == run_json
    assert leftovers(run) == [] and not (run / "actors.json").exists()
    resumed = workbench("train", "--resume", "--out", str(run), "--checkpoint-every", "1", "--no-progress")
    assert resumed.returncode == exit_codes.OK, resumed.stderr
    assert json.loads((run / "run.json").read_text())["status"] == "complete" and whole.status == "complete"
    assert (run / "actors.json").read_bytes() == (tmp_path / "whole" / "actors.json").read_bytes()
    assert [r["update"] for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())] == [1, 2, 3]


def test_identify_on_a_full_disk_writes_nothing_and_succeeds_once_there_is_space(tmp_path):
    out = tmp_path / "models" / "s01.json"
    args = ("identify", str(DATA / "subject01.csv.gz"), "--subject", "S1", "--out", str(out))
    failed = workbench(*args, limit_bytes=50_000)                 # the model fits, its plot does not
    assert failed.returncode == exit_codes.WRITE_FAILED, failed.stderr
    assert f"cannot write {out.with_suffix('.png')}: file too large" in failed.stderr
    assert sorted(p.name for p in out.parent.iterdir()) == []
    done = workbench(*args)
    assert done.returncode == exit_codes.OK, done.stderr
    assert sorted(p.name for p in out.parent.iterdir()) == ["s01.json", "s01.png"]


def test_report_on_a_full_disk_leaves_no_report_and_succeeds_once_there_is_space(tmp_path):
    from rl.training import TrainOptions, train

    cfg, env = _tiny()
    run = tmp_path / "run"
    train(4, run, config=cfg, env_config=env, options=TrainOptions(progress=False))
    out = tmp_path / "report"
    failed = workbench("report", "--run", str(run), "--out", str(out), limit_bytes=20_000)
    assert failed.returncode == exit_codes.WRITE_FAILED, failed.stderr
    assert f"cannot write {out}" in failed.stderr and "file too large" in failed.stderr
    assert not (out / "report.html").exists() and leftovers(out) == []
    done = workbench("report", "--run", str(run), "--out", str(out))
    assert done.returncode == exit_codes.OK, done.stderr
    assert (out / "report.html").stat().st_size > 20_000


REPRODUCE = ("reproduce", "--steps", "9600", "--seeds", "1", "--settings", "2,4,6,8", "--episodes", "1",
             "--workers", "1", "--no-progress")


@pytest.mark.slow
def test_reproduce_on_a_full_disk_fails_named_and_resumes_once_there_is_space(tmp_path):
    out = tmp_path / "O"
    failed = workbench(*REPRODUCE, "--out", str(out), limit_bytes=100_000)    # a checkpoint is ~230 KiB
    assert failed.returncode == exit_codes.WRITE_FAILED, failed.stderr
    assert "checkpoint.pt: file too large" in failed.stderr and "needed" in failed.stderr
    assert leftovers(out) == [] and not list(out.rglob("checkpoint.pt")) and not (out / "tables.json").exists()
    done = workbench(*REPRODUCE, "--out", str(out))
    assert done.returncode == exit_codes.OK, done.stderr
    assert json.loads((out / "tables.json").read_text())["seeds"] == [0] and leftovers(out) == []


@pytest.mark.slow
def test_study_on_a_full_disk_fails_named_and_carries_on_once_there_is_more_space(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for subject in ("subject01", "subject13"):
        for suffix in (".csv.gz", ".json"):
            shutil.copyfile(DATA / f"{subject}{suffix}", data / f"{subject}{suffix}")
    out = tmp_path / "S"
    args = ("study", "--out", str(out), "--data", str(data), "--settings", "2", "--seeds", "1", "--steps", "9600",
            "--episodes", "1", "--max-redesigns", "0", "--episode-s", "5", "--workers", "1", "--no-progress")
    failed = workbench(*args, limit_bytes=4_000)                 # an identified model is ~7 KiB
    assert failed.returncode == exit_codes.WRITE_FAILED, failed.stderr
    assert f"cannot write {out / 'models'}" in failed.stderr and "file too large" in failed.stderr
    assert leftovers(out) == [] and not list((out / "models").glob("*.json"))
    more = workbench(*args, limit_bytes=100_000)                 # the models fit now, a checkpoint does not
    assert more.returncode == exit_codes.WRITE_FAILED, more.stderr
    assert "checkpoint.pt: file too large" in more.stderr
    assert sorted(p.name for p in (out / "models").glob("*.json")) == ["subject01.json", "subject13.json"]
    assert leftovers(out) == []


def test_a_session_log_that_runs_out_of_space_raises_the_same_named_error(tmp_path):
    """The runtime turns this OSError into its protective stop (tests/test_controller_stop.py)."""
    path = tmp_path / "s.csv"
    code = ("import sys\nfrom submodels.errors import WriteFailure\n"
            "from workbench.robot.session_log import SessionLogWriter\n"
            "w = SessionLogWriter(sys.argv[1], ('time_s', 'x'), block_rows=100)\n"
            "try:\n    for i in range(100_000):\n        w.append((i * 0.01, 1.0))\n"
            "except WriteFailure as exc:\n    print(isinstance(exc, OSError), exc.errno, w.rows_written)\n"
            "    print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, env=_env(),
                         check=True, timeout=120, preexec_fn=_file_size_limit(20_000)).stdout.splitlines()
    ok, code_, rows = out[0].split()
    assert ok == "True" and int(code_) == errno.EFBIG and int(rows) > 0
    assert out[1].startswith(f"cannot write {path}: file too large") and "needed" in out[1]
    lines = path.read_text().split("\n")
    complete = lines[1:-1]                            # the header, whole rows, a torn last line (or "")
    assert len(complete) >= int(rows) and all(len(ln.split(",")) == 2 for ln in complete)
    assert path.stat().st_size <= 20_000              # every block reported written is on disk
