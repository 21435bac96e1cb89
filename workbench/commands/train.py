"""``workbench train``: train the dual-agent pair on one setting (Procedure Step 1)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import types
import typing

from submodels.errors import ConfigError, InputError
from workbench import exit_codes
from workbench.commands import _options

HELP = "train the human and machine agents (dual-agent PPO) on one setting; writes RUN/"

# PPOConfig fields with their own spelling on the command line
_RENAMED = {"total_steps": "steps"}


def _ppo_fields():
    from rl.ppo_config import PPOConfig

    hints = typing.get_type_hints(PPOConfig)
    help_ = PPOConfig.field_help()
    for f in dataclasses.fields(PPOConfig):
        yield f, hints[f.name], help_.get(f.name, "")


def add_ppo_arguments(parser: argparse.ArgumentParser) -> None:
    """One option per :class:`rl.ppo.PPOConfig` field, its docstring as help (``--steps`` for total_steps)."""
    group = parser.add_argument_group("PPO hyper-parameters (rl.ppo.PPOConfig)")
    for f, hint, text in _ppo_fields():
        flag = "--" + _RENAMED.get(f.name, f.name).replace("_", "-")
        default_text = f" (default {f.default})"
        if hint is bool:
            group.add_argument(flag, dest=f"ppo_{f.name}", action=argparse.BooleanOptionalAction, default=None,
                               help=text + default_text)
        else:
            args = [t for t in typing.get_args(hint) if t is not type(None)]
            base = args[0] if args else hint          # ``float | None`` -> float
            group.add_argument(flag, dest=f"ppo_{f.name}", type=base, default=None, metavar=f.name.upper(),
                               help=text + default_text)


def ppo_config_from_args(args: argparse.Namespace, base=None):
    """A :class:`PPOConfig` from ``base`` (default: the defaults) with the options given on the command line."""
    from rl.ppo_config import PPOConfig

    base = base or PPOConfig()
    changes = {f.name: getattr(args, f"ppo_{f.name}") for f, _, _ in _ppo_fields()
               if getattr(args, f"ppo_{f.name}", None) is not None}
    try:
        return dataclasses.replace(base, **changes)
    except ConfigError as exc:
        raise InputError(exc.reason, column=exc.column) from None


def ppo_overrides_given(args: argparse.Namespace) -> bool:
    return any(getattr(args, f"ppo_{f.name}", None) is not None for f, _, _ in _ppo_fields())


def env_config_from_args(pairs):
    """An :class:`rl.simulator.EnvConfig` from ``KEY=VALUE`` strings (values parsed as JSON, else text)."""
    from rl.simulator import EnvConfig

    data = {}
    for item in pairs or []:
        if "=" not in item:
            raise InputError(f"expected KEY=VALUE, got {item!r}", column="--env")
        key, value = item.split("=", 1)
        try:
            data[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            data[key.strip()] = value
    if not data:
        return None
    try:
        return EnvConfig.from_dict(data)
    except (ConfigError, TypeError) as exc:
        raise InputError(str(exc), column="--env") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--setting", type=int, default=None,
                        help="paper setting 1-8 (Table 2); with --controllers, whose reward weights to use")
    parser.add_argument("--model", default=None, metavar="MODEL.json",
                        help="subject model (dammrl.submodels/1); default: with --workspace the subject's newest, "
                             "else the default SubjectModel()")
    parser.add_argument("--model-bank", default=None, metavar="MODELBANK.json",
                        help="train one policy pair over a bank of sub-models (dammrl.model-bank/1, from workbench "
                             "bank): each episode draws its subject with the cluster weights, and the agents observe "
                             "the multiple-model (MMAE) posterior over the bank (--no-observe-bank: not)")
    parser.add_argument("--observe-bank", action=argparse.BooleanOptionalAction, default=True,
                        help="with --model-bank, the MMAE posterior in the observations (default on)")
    parser.add_argument("--perturb", type=int, default=0, metavar="N",
                        help="with --model-bank, also train on N perturbations of each bank member within its "
                             "cluster's spread (gain, delay, rise time; seeded by --seed; default 0)")
    parser.add_argument("--member-weights", default="cluster", metavar="RULE",
                        help="with --model-bank, each member's share of the episodes: cluster (its cluster's "
                             "weight, default) or uniform (an equal share)")
    parser.add_argument("--controllers", dest="bank", default=None, metavar="CONTROLLERS.json",
                        help="designed sub-controller banks (dammrl.controller-bank/1, from workbench design) instead "
                             "of the paper's")
    parser.add_argument("--seed", type=int, default=0, help="seed of torch and of every rollout (default 0)")
    parser.add_argument("--out", default=None, metavar="RUN",
                        help="run directory to write, or --workspace DIR --subject ID")
    parser.add_argument("--resume", action="store_true", help="continue the run in RUN/ from its checkpoint")
    parser.add_argument("--checkpoint-every", type=int, default=5, metavar="U",
                        help="write checkpoint.pt every U updates (default 5, and at the end)")
    parser.add_argument("--env", action="append", metavar="KEY=VALUE",
                        help="environment option (rl.simulator.EnvConfig field), e.g. --env episode_s=10; repeatable")
    parser.add_argument("--tensorboard", metavar="DIR", default=None,
                        help="also log the per-update metrics (CleanRL's tags) to this TensorBoard directory "
                             "(the [tensorboard] extra)")
    _options.add_progress(parser, "a progress bar")
    _options.add_workspace(parser, workspace_help="train on the subject's newest model (unless --model) and commit "
                           "the run to its workspace as runs/run-sN-vNNN/ (run-controllers-vNNN/ with --controllers)")
    add_ppo_arguments(parser)


@_options.locks_output()
def run(args: argparse.Namespace) -> int:
    from rl.training import TrainOptions, train
    from submodels.model_bank import check_member_weights

    if args.setting is None and args.bank is None and not args.resume:
        raise InputError("give --setting N (paper setting 1-8) or --controllers CONTROLLERS.json", column="--setting")
    to_workspace = _options.writes_to_workspace(args)
    if to_workspace and args.resume:
        raise InputError("a committed run is never written again: resume a run outside a workspace (--out RUN)",
                         column="--resume")
    model = None if args.model_bank else _options.input_path(args, "model", "models", "model", ".json",
                                                             flag="--model", what="subject model", required=False)
    if args.model_bank and args.model:
        raise InputError("give --model or --model-bank, not both", column="--model-bank")
    if args.perturb and not args.model_bank:
        raise InputError("--perturb perturbs the members of a --model-bank; give one", column="--perturb")
    if args.member_weights != "cluster" and not args.model_bank:
        raise InputError("--member-weights weighs the members of a --model-bank; give one", column="--member-weights")
    check_member_weights(args.member_weights, column="--member-weights")
    # on --resume the run's own configuration is used unless options are given (then they must agree)
    config = None if args.resume and not ppo_overrides_given(args) else ppo_config_from_args(args)
    env_config = env_config_from_args(args.env)
    with _run_directory(args, model, to_workspace) as st:
        result = train(args.setting, st.path, model=model, bank=args.bank, config=config, seed=args.seed,
                       env_config=env_config, resume=args.resume, model_bank=args.model_bank,
                       options=TrainOptions(checkpoint_every=args.checkpoint_every,
                                            progress=_options.progress_enabled(args), log=_options.say(args),
                                            tensorboard=args.tensorboard, observe_bank=args.observe_bank,
                                            perturb=args.perturb, member_weights=args.member_weights))
    out = st.final_path
    ret = "-" if result.final_return is None else f"{result.final_return:.6g}"
    print(f"{out}: {result.status}, {result.updates} updates, {result.global_step} steps in "
          f"{result.wall_time_s:.1f} s ({result.steps_per_second:.0f} steps/s); last mean episode return {ret}")
    return exit_codes.OK


@contextlib.contextmanager
def _run_directory(args: argparse.Namespace, model: str | None, to_workspace: bool):
    """Where the run is written: ``--out RUN``, or a staged run committed to the subject's workspace."""
    if not to_workspace:
        yield types.SimpleNamespace(path=args.out, final_path=args.out)
        return
    ws = _options.workspace(args, create=True)
    label = "controllers" if args.bank else f"s{args.setting}"
    inputs = [p for p in (model, args.bank, args.model_bank) if p is not None]
    params = {"setting": args.setting, "bank": args.bank, "model": model, "model_bank": args.model_bank,
              "observe_bank": args.observe_bank, "perturb": args.perturb,
              "member_weights": args.member_weights, "env": args.env or [],
              "ppo": {f.name: getattr(args, f"ppo_{f.name}") for f, _, _ in _ppo_fields()
                      if getattr(args, f"ppo_{f.name}", None) is not None}}
    with ws.new_artifact("runs", f"run-{label}", directory=True, inputs=inputs, parameters=params, seed=args.seed,
                         command="workbench train") as st:
        yield st
