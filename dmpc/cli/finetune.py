"""`dmpc finetune`: interactive reward-weighted finetuning of the prior; every FinetuneConfig field is a flag.

Task overrides follow as ``key=value`` arguments (``dmpc finetune --checkpoint C --task tasks/walk.yaml
planner.n_candidates=8``), like ``dmpc run``. Under ``torchrun --nproc_per_node=N -m dmpc finetune ...`` the
ranks share the envs and the update is data-parallel (dmpc.apps.finetune); rank 0 writes and prints.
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
    from dmpc.apps.distributed import is_main_process, quiet_errors_off_main
    from dmpc.apps.finetune import FinetuneConfig, finetune
    from dmpc.cli.flags import config_values

    with quiet_errors_off_main():
        values = config_values(args, FinetuneConfig, skip=("overrides",))
        values["overrides"] = [*values.get("overrides", []), *args.overrides]
        cfg = FinetuneConfig(**values)
        result = finetune(cfg)
    if not is_main_process():  # under torchrun rank 0 reports
        return 0
    last = result.history[-1] if result.history else {}
    print(json.dumps({"out": str(result.path), "iterations": result.iteration,
                      "return_curve": [h["return_mean"] for h in result.history],
                      "env_steps_total": last.get("env_steps_total", 0)}))
    return 0
