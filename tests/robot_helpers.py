"""Helpers shared by the robot tests and ``benchmarks/bench_deploy.py``: actors files and a robot-sim child.

A randomly initialised actor is a legitimate stand-in for a trained one at deployment: the
runtime, the link and the safety layer do not depend on what the weights are, only on the
file format (``dammrl.actors/1``) and the observation and action sizes.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from rl.numpy_policy import ActorsFile, NumpyActor
from rl.simulator import (
    HUMAN_OBS_NAMES,
    HUMAN_OBS_SCALE,
    MACHINE_OBS_NAMES,
    MACHINE_OBS_SCALE,
    N_INDICATOR_LEVELS,
    EnvConfig,
)
from submodels.errors import InputError
from submodels.settings import load_setting
from workbench.commands import deploy, robot_sim


def random_actor(obs_dim: int, n_actions: int, obs_std: np.ndarray, rng: np.random.Generator,
                 hidden: int = 32, weight_scale: float = 0.5) -> NumpyActor:
    """A 3-layer tanh MLP actor with Gaussian weights (``weight_scale / sqrt(fan_in)``)."""
    sizes = (obs_dim, hidden, hidden, n_actions)
    ws = tuple(rng.normal(0.0, weight_scale / np.sqrt(i), size=(o, i)) for i, o in zip(sizes[:-1], sizes[1:]))
    bs = tuple(rng.normal(0.0, 0.1, size=o) for o in sizes[1:])
    return NumpyActor(ws, bs, ("tanh", "tanh", "none"), np.zeros(obs_dim), np.asarray(obs_std, dtype=float))


def random_actors_file(path: str | Path, *, setting: int = 4, seed: int = 0, config: EnvConfig | None = None,
                       hidden: int = 32, rest_bias: float = 0.0) -> Path:
    """Write a ``dammrl.actors/1`` file with seeded random actors for the paper's ``setting``.

    ``rest_bias`` is added to the human actor's logit of the rest action (indicator 0): an
    untrained virtual human that keeps asking for sustained effort drives the pedal out of
    the range of motion (as it should trip), while one biased to rest behaves like a
    cautious trained policy, with occasional effort cues.
    """
    rng = np.random.default_rng(seed)
    s = load_setting(setting)
    cfg = config or EnvConfig()
    human = random_actor(5, N_INDICATOR_LEVELS, HUMAN_OBS_SCALE, rng, hidden)
    if rest_bias:
        b = human.biases[-1].copy()
        b[N_INDICATOR_LEVELS // 2] += rest_bias
        human = NumpyActor(human.weights, human.biases[:-1] + (b,), human.activations, human.obs_mean, human.obs_std)
    actors = {"human": human, "machine": random_actor(6, len(s.machine_pid), MACHINE_OBS_SCALE, rng, hidden)}
    return ActorsFile(actors, s.to_dict(), cfg.to_dict()).save(path)


def coach_actors_file(path: str | Path, *, setting: int = 4, config: EnvConfig | None = None,
                      cue_threshold_deg: float = 2.0, switch_threshold_deg: float = 3.0,
                      sharpness: float = 8.0) -> Path:
    """Write a ``dammrl.actors/1`` file with hand-set weights that behave like a sensible coach.

    The virtual human cues ``v = +1`` (press the toes) when the tracking error ``e = r_p - p``
    exceeds ``cue_threshold_deg``, ``v = -1`` (press the heel) below ``-cue_threshold_deg``, and
    rest otherwise; the machine picks PID 1 (the stiffer one in Table 2) when ``|e|`` exceeds
    ``switch_threshold_deg`` and PID 2 otherwise. Two tanh units per agent, in the ordinary
    actor format, so deployment tests exercise cue changes, the human PD drive, the subject's
    response and machine switching with a deterministic, bounded policy.
    """
    s = load_setting(setting)
    if len(s.machine_pid) != 2:
        raise ValueError("the coach is written for a two-PID machine bank")
    cfg = config or EnvConfig()
    k = float(sharpness)
    h_err = HUMAN_OBS_NAMES.index("e_deg")
    m_err = MACHINE_OBS_NAMES.index("e_deg")

    def units(obs_dim, err_index, std, threshold):
        w = np.zeros((2, obs_dim))
        w[0, err_index], w[1, err_index] = k, -k                  # on e / std
        b = np.full(2, -k * threshold / std[err_index])
        return w, b

    w1, b1 = units(5, h_err, HUMAN_OBS_SCALE, cue_threshold_deg)
    # logits of actions 0..4 (v = -2..2): rest 0; +1 and -1 follow their unit; +-2 never
    w2 = np.array([[0, 0], [0, 4.0], [0, 0], [4.0, 0], [0, 0]])
    b2 = np.array([-20.0, -1.0, 0.0, -1.0, -20.0])
    human = NumpyActor((w1, w2), (b1, b2), ("tanh", "none"), np.zeros(5), np.asarray(HUMAN_OBS_SCALE, float))
    u1, c1 = units(6, m_err, MACHINE_OBS_SCALE, switch_threshold_deg)
    v2 = np.array([[2.0, 2.0], [0.0, 0.0]])
    c2 = np.array([2.0, 0.0])
    machine = NumpyActor((u1, v2), (c1, c2), ("tanh", "none"), np.zeros(6), np.asarray(MACHINE_OBS_SCALE, float))
    return ActorsFile({"human": human, "machine": machine}, s.to_dict(), cfg.to_dict()).save(path)


def command_main(command, name: str, argv: list[str] | None = None) -> int:
    """One ``workbench`` command (its own ``add_arguments`` and ``run``) without the CLI dispatcher.

    ``workbench`` builds every sub-command's parser at start-up, and one of them imports torch
    (about 2 s); a child process per test would pay that each time. Errors are handled as
    :func:`workbench.cli.main` handles them (message, exit code 2; Ctrl-C 130).
    """
    parser = argparse.ArgumentParser(prog=f"workbench {name}", description=command.HELP)
    command.add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return int(command.run(args) or 0)
    except InputError as exc:
        print(f"workbench {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def robot_sim_main(argv: list[str] | None = None) -> int:
    """The ``workbench robot-sim`` command without the CLI dispatcher (see :func:`command_main`)."""
    return command_main(robot_sim, "robot-sim", argv)


def deploy_main(argv: list[str] | None = None) -> int:
    """The ``workbench deploy`` command without the CLI dispatcher (see :func:`command_main`)."""
    return command_main(deploy, "deploy", argv)


#: The robot ends every parametrised robot suite runs against (``robot-sim --end``).
ROBOT_ENDS = ("python", "cpp")


def robot_end_args(end: str) -> tuple[str, ...]:
    """The ``robot-sim`` arguments selecting ``end``; skips the test when the C++ end is not built.

    ``./run test`` (and CI) builds it, so the C++ end is skipped only where there is no compiler.
    """
    if end == "cpp" and not os.access(robot_sim.CPP_BINARY, os.X_OK):
        import pytest

        pytest.skip(f"the C++ robot end is not built ({robot_sim.CPP_BINARY}); ./run test builds it")
    return ("--end", end)


def _child_url(proc: subprocess.Popen, pattern: str, what: str) -> str:
    """The address a robot child prints on its first stdout line (the child is killed if there is none)."""
    line = proc.stdout.readline()
    m = re.search(pattern, line)
    if not m:
        proc.kill()
        proc.wait()
        raise RuntimeError(f"{what} did not start: {line!r}")
    return m.group(0)


class CppRobotServer:
    """The C++ robot end (``dammrl-robot-sim``) behind the part of :class:`RobotSimServer`'s interface the suites use.

    A child process on an ephemeral loopback port; ``sessions`` are read from its event lines
    (``robot-sim-event: {json}`` on stderr), ``operator_reset`` is SIGUSR1, the reset button.
    Parameters as :class:`workbench.robot.server.RobotSimServer` (``limits`` travel in a limits file,
    the key in a key file; ``log`` and ``truth`` are the Python end's only).
    """

    def __init__(self, subject=None, *, limits=None, options=None, key: bytes | None = None, log=None, truth=None):
        import tempfile

        from workbench.robot.server import RobotSimOptions

        robot_end_args("cpp")
        opts = options or RobotSimOptions()
        self._dir = Path(tempfile.mkdtemp(prefix="dammrl-cpp-robot-"))
        self.key, self.host, self.speed = key, opts.host, opts.speed
        args = [str(robot_sim.CPP_BINARY), "--port", "0", "--host", opts.host, "--speed", repr(float(opts.speed)),
                "--seed", str(opts.seed), "--stop-linger", repr(float(opts.stop_linger_s))]
        if opts.sessions is not None:
            args += ["--sessions", str(opts.sessions)]
        if not opts.elastic:
            args.append("--strict-timing")
        values = {} if limits is None else {k: v for k, v in limits.to_dict().items() if k != "schema"}
        if values:
            path = self._dir / "limits.toml"
            path.write_text('schema = "dammrl.robot_limits/1"\n' + "".join(f"{k} = {v!r}\n" for k, v in values.items()))
            args += ["--limits", str(path)]
        if subject is not None:
            args += ["--model", str(subject.save(self._dir / "subject.json"))]
        if key is not None:
            kf = self._dir / "key"
            kf.write_bytes(key)
            os.chmod(kf, 0o600)
            args += ["--key-file", str(kf)]
        faults = opts.faults
        for f in faults:
            args += ["--fault", f"{f.kind}@{f.at_s!r}" + (f":{f.arg}" if f.arg is not None else "")]
        self.args = args
        self.proc = None
        self.url: str | None = None
        self._err = self._dir / "stderr.txt"
        self._reset_seen = 0

    def start(self) -> "CppRobotServer":
        with open(self._err, "w") as err:
            self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=err, text=True)
        self.url = _child_url(self.proc, r"tcp://\S+:\d+", "the C++ robot end")
        self.port = int(self.url.rsplit(":", 1)[1])
        return self

    def _events(self) -> list[dict]:
        import json

        out = []
        for line in self._err.read_text(errors="replace").splitlines():
            if line.startswith("robot-sim-event: "):
                try:
                    out.append(json.loads(line[len("robot-sim-event: "):]))
                except ValueError:
                    pass                      # a line being written
        return out

    @property
    def sessions(self) -> list:
        from types import SimpleNamespace

        found: dict[int, SimpleNamespace] = {}
        for e in self._events():
            if e["event"] == "session_start":
                found[e["index"]] = SimpleNamespace(outcome="running", stop_cause=None, configured=False, wall_end_s=0.0,
                                                    samples_sent=0, commands_applied=0, rejected=[])
            elif e["event"] == "session_end":
                found[e["index"]] = SimpleNamespace(**{k: v for k, v in e.items() if k not in ("event", "index", "latched")})
        return [found[i] for i in sorted(found)]

    @property
    def latched_stop(self) -> str | None:
        cause = None
        for e in self._events():
            if e["event"] == "session_end" and e.get("latched"):
                cause = e["latched"]
            elif e["event"] == "operator_reset":
                cause = None
        return cause

    def operator_reset(self) -> str | None:
        """SIGUSR1 (the reset button); waits for the robot to take it and returns the cause it cleared."""
        import signal
        import time

        cause = self.latched_stop
        before = sum(e["event"] == "operator_reset" for e in self._events())
        self.proc.send_signal(signal.SIGUSR1)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and sum(e["event"] == "operator_reset" for e in self._events()) == before:
            time.sleep(0.005)
        return cause

    def join(self, timeout_s: float | None = None) -> None:
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pass

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc is not None and self.proc.stdout:
            self.proc.stdout.close()

    def __enter__(self) -> "CppRobotServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def robot_server(end: str):
    """The robot server class of ``end``: :class:`RobotSimServer` (Python) or :class:`CppRobotServer`."""
    if end == "cpp":
        return CppRobotServer
    from workbench.robot.server import RobotSimServer

    return RobotSimServer


class RobotSimProcess:
    """``workbench robot-sim`` in a child process on an ephemeral loopback port (a context manager).

    The child is this interpreter running the robot-sim command (through the full ``workbench``
    CLI with ``via_cli=True``, else this file as a script, i.e. :func:`robot_sim_main`); its
    first stdout line gives the address. On exit the child is waited for, and killed (by its
    own pid) if it is still running after ``timeout_s``.

    Parameters
    ----------
    *args : str
        Extra ``robot-sim`` arguments (``--speed``, ``--fault``, ...).
    stderr_path : Path, optional
        Where the child's messages go (default: discarded).
    timeout_s : float, default 10
    """

    def __init__(self, *args: str, stderr_path: Path | None = None, timeout_s: float = 10.0, via_cli: bool = False):
        self.args = args
        self.via_cli = via_cli
        self.stderr_path = stderr_path
        self.timeout_s = timeout_s
        self.proc = None
        self.url: str | None = None
        self.returncode: int | None = None

    def __enter__(self) -> "RobotSimProcess":
        err = open(self.stderr_path, "w") if self.stderr_path else subprocess.DEVNULL
        try:
            entry = ["-m", "workbench", "robot-sim"] if self.via_cli else [str(Path(__file__).resolve())]
            self.proc = subprocess.Popen([sys.executable, *entry, "--port", "0", *self.args],
                                         stdout=subprocess.PIPE, stderr=err, text=True)
        finally:
            if self.stderr_path:
                err.close()
        self.url = _child_url(self.proc, r"tcp://127\.0\.0\.1:\d+", "robot-sim")
        return self

    def wait(self, timeout_s: float | None = None) -> int:
        """Wait for the child to exit (killing it after ``timeout_s``, default the instance's); its exit code."""
        try:
            self.returncode = self.proc.wait(self.timeout_s if timeout_s is None else timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.returncode = self.proc.wait()
        return self.returncode

    def kill(self) -> None:
        """SIGKILL the child (a crash: no BYE, no STOP, the kernel closes its sockets)."""
        self.proc.kill()

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            self.wait()
            self.proc.stdout.close()


__all__ = ["ROBOT_ENDS", "robot_end_args", "CppRobotServer", "robot_server", "random_actor", "random_actors_file", "coach_actors_file", "RobotSimProcess", "robot_sim_main",
           "deploy_main", "command_main"]


if __name__ == "__main__":          # the child of RobotSimProcess, or ``robot_helpers.py deploy ...``
    if sys.argv[1:2] == ["deploy"]:
        sys.exit(deploy_main(sys.argv[2:]))
    sys.exit(robot_sim_main())
