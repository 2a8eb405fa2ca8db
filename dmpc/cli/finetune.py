"""`dmpc finetune`: interactive reward-weighted finetuning of the prior; every FinetuneConfig field is a flag.

Task overrides follow as ``key=value`` arguments (``dmpc finetune --checkpoint C --task tasks/walk.yaml
planner.n_candidates=8``), like ``dmpc run``.
"""

from __future__ import annotations

import argparse
import json

from dmpc.cli import command


def _args(p: argparse.ArgumentParser) -> None:
    from dmpc.apps.finetune import FinetuneConfig
    from dmpc.cli.flags import config_flags

    config_flags(p, FinetuneConfig, skip=("overrides",))
    p.add_argument("overrides", nargs="*", help="Hydra overrides of the task, key=value")


@command("finetune", "finetune the prior by reward-weighted denoising on planner rollouts (resumable)", _args)
def _finetune(args: argparse.Namespace) -> int:
    from dmpc.apps.finetune import FinetuneConfig, finetune
    from dmpc.cli.flags import config_values

    values = config_values(args, FinetuneConfig, skip=("overrides",))
    values["overrides"] = [*values.get("overrides", []), *args.overrides]
    cfg = FinetuneConfig(**values)
    result = finetune(cfg)
    last = result.history[-1] if result.history else {}
    print(json.dumps({"out": str(result.path), "iterations": result.iteration,
                      "return_curve": [h["return_mean"] for h in result.history],
                      "env_steps_total": last.get("env_steps_total", 0)}))
    return 0
