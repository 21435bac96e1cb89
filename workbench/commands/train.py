"""``workbench train``: train the dual-agent pair on one setting (Procedure Step 1)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing

from submodels.errors import ConfigError, InputError

HELP = "train the human and machine agents (dual-agent PPO) on one setting; writes RUN/"

# PPOConfig fields with their own spelling on the command line
_RENAMED = {"total_steps": "steps"}


def _ppo_fields():
    from rl.ppo import PPOConfig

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
    from rl.ppo import PPOConfig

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
                        help="subject model (dammrl.submodels/1); default: the default SubjectModel()")
    parser.add_argument("--controllers", "--bank", dest="bank", default=None, metavar="CONTROLLERS.json",
                        help="designed sub-controller banks (dammrl.controller-bank/1, from workbench design) instead "
                             "of the paper's; --bank is the old name of this option, still accepted")
    parser.add_argument("--seed", type=int, default=0, help="seed of torch and of every rollout (default 0)")
    parser.add_argument("--out", required=True, metavar="RUN", help="run directory to write")
    parser.add_argument("--resume", action="store_true", help="continue the run in RUN/ from its checkpoint")
    parser.add_argument("--checkpoint-every", type=int, default=5, metavar="U",
                        help="write checkpoint.pt every U updates (default 5, and at the end)")
    parser.add_argument("--env", action="append", metavar="KEY=VALUE",
                        help="environment option (rl.simulator.EnvConfig field), e.g. --env episode_s=10; repeatable")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_ppo_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from rl.train import train

    if args.setting is None and args.bank is None and not args.resume:
        raise InputError("give --setting N (paper setting 1-8) or --controllers CONTROLLERS.json", column="--setting")
    # on --resume the run's own configuration is used unless options are given (then they must agree)
    config = None if args.resume and not ppo_overrides_given(args) else ppo_config_from_args(args)
    result = train(args.setting, args.out, model=args.model, bank=args.bank, config=config, seed=args.seed,
                   env_config=env_config_from_args(args.env), resume=args.resume,
                   checkpoint_every=args.checkpoint_every, progress=not args.no_progress)
    ret = "-" if result.final_return is None else f"{result.final_return:.6g}"
    print(f"{args.out}: {result.status}, {result.updates} updates, {result.global_step} steps in "
          f"{result.wall_time_s:.1f} s ({result.steps_per_second:.0f} steps/s); last mean episode return {ret}")
    return 0
