"""Wall time of a new patient: Step 0 recordings -> a deployable, spec-checked policy (``workbench new-patient``).

Setup (untimed, reported): every bundled subject but ``--subject`` is identified, their models are
clustered into a bank of ``--clusters`` representatives, and one policy is trained over that bank for
``--bank-steps`` decisions (``workbench train --model-bank``), unless ``--policy RUN`` names a stored one.

Timed, in the same run:

* **new patient**: :func:`workbench.new_patient.new_patient` on the left-out subject's recordings
  (import, identify, fine-tune the bank policy ``--steps`` decisions, a simulated session checked
  against the design specification; no redesign, so the time is that of one pass);
* **peer, own policy**: the Procedure without the bank: the same recordings identified, a policy
  trained from scratch on the subject's model for ``--own-steps`` decisions, the same check.

Prints JSON: each path's stages and wall time, whether its policy meets the specification, the
ratio of the two, and the target (60 s from recording to deployable policy).

Usage: ``python benchmarks/bench_new_patient.py [--subject subject01] [--setting 4] [--steps 19200]
[--bank-steps 200000] [--own-steps 200000] [--policy RUN] [--out FILE.json]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from workbench.benchmarking import emit, machine

TARGET_S = 60.0


def bank_policy(tmp: Path, subject: str, setting: int, clusters: int, steps: int) -> tuple[Path, dict]:
    """Train the stored policy over a bank of every other bundled subject's identified model."""
    from identification import identify
    from identification.bank import build_bank
    from rl import TrainOptions, train
    from rl.ppo_config import PPOConfig
    from workbench.pipeline import bundled_data_dir, bundled_recordings

    t0 = time.perf_counter()
    others = sorted({p.name.split(".")[0].split("_")[0] for p in bundled_data_dir().glob("subject*.csv*")} - {subject})
    models = [identify([str(p) for p in bundled_recordings(s)], subject=s).to_subject_model() for s in others]
    bank = build_bank(models, min(clusters, len(models)), seed=0)
    bank_path = bank.save(tmp / "MODELBANK.json")
    t1 = time.perf_counter()
    out = tmp / "bank-policy"
    train(setting, out, model_bank=bank_path, config=PPOConfig(total_steps=steps),
          options=TrainOptions(progress=False, log=lambda _s: None))
    return out, {"subjects": others, "identify_s": t1 - t0, "train_s": time.perf_counter() - t1, "steps": steps}


def own_policy(tmp: Path, subject: str, setting: int, steps: int, seed: int) -> dict:
    """The peer: identify, train from scratch on the subject's own model, the same check."""
    from workbench import pipeline
    from workbench.redesign_loop import check_simulated, simulate_step
    from workbench.session_spec import SessionSpec
    from submodels.subject import ModelFile
    from workbench.workspace import SubjectWorkspace, import_recordings

    stages = {}
    t = time.perf_counter()
    ws = SubjectWorkspace(tmp / "own", subject)
    recs = import_recordings(ws, pipeline.bundled_recordings(subject), command="bench")
    model = ModelFile.read(pipeline.identify_step(ws, recs, command="bench"))
    stages["import+identify"] = time.perf_counter() - t
    t = time.perf_counter()
    run = pipeline.train_step(ws, [pipeline.TrainSpec("own", setting=setting)], model,
                              pipeline.TrainBudget(steps, seed, 4), workers=1, command="bench")["own"]
    stages["train"] = time.perf_counter() - t
    t = time.perf_counter()
    sim = simulate_step(ws, run, model, seed, "bench")
    check = check_simulated(sim, SessionSpec.load(), model.model, None, sim.name)
    stages["check"] = time.perf_counter() - t
    return {"stages_s": stages, "wall_s": sum(stages.values()), "passed": check.passed, "steps": steps,
            "failures": check.failures}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subject", default="subject01")
    ap.add_argument("--setting", type=int, default=4)
    ap.add_argument("--steps", type=int, default=19_200, help="fine-tuning budget [decisions]")
    ap.add_argument("--bank-steps", type=int, default=200_000, help="the stored bank policy's budget (setup)")
    ap.add_argument("--own-steps", type=int, default=200_000, help="the peer's budget, from scratch")
    ap.add_argument("--clusters", type=int, default=3)
    ap.add_argument("--policy", default=None, help="a stored policy run to start from (skips the setup)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    from workbench.new_patient import NewPatientOptions, new_patient
    from workbench.pipeline import bundled_recordings

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if args.policy:
            policy, setup = Path(args.policy), {"policy": args.policy}
        else:
            policy, setup = bank_policy(tmp, args.subject, args.setting, args.clusters, args.bank_steps)
        t = time.perf_counter()
        res = new_patient(bundled_recordings(args.subject), root=tmp / "patients", subject=args.subject,
                          policy=policy, options=NewPatientOptions(steps=args.steps, seed=args.seed, max_redesigns=0))
        wall = time.perf_counter() - t
        own = own_policy(tmp, args.subject, args.setting, args.own_steps, args.seed)
    emit({"benchmark": "new_patient", "machine": machine(), "subject": args.subject, "setting": args.setting,
          "setup": setup,
          "new_patient": {"wall_s": wall, "stages_s": {s["stage"]: s["seconds"] for s in res.stages},
                          "passed": res.passed, "failures": res.check.failures, "steps": args.steps},
          "peer_own_policy": own, "ratio_own_over_new_patient": own["wall_s"] / wall,
          "target_s": TARGET_S, "meets_target": wall <= TARGET_S and res.passed}, args.out)


if __name__ == "__main__":
    main()
