"""`dmpc train-policy`: fit the Diffusion Policy baseline on a dataset; every PolicyConfig field is a flag."""

from __future__ import annotations

import argparse

from dmpc.cli import command
from dmpc.cli.flags import config_flags, config_values


def _args(p: argparse.ArgumentParser) -> None:
    from dmpc.apps.policy import PolicyConfig

    config_flags(p, PolicyConfig)


@command("train-policy", "train the Diffusion Policy baseline (actions given the observation) on a dataset", _args)
def _train_policy(args: argparse.Namespace) -> int:
    from dmpc.apps.distributed import quiet_errors_off_main
    from dmpc.apps.policy import PolicyConfig, train_policy

    with quiet_errors_off_main():  # under torchrun: the refusal is printed once, by rank 0
        cfg = PolicyConfig.parse(config_values(args, PolicyConfig))
        result = train_policy(cfg)
    val = f", validation loss {result.val_loss:.4f}" if result.val_loss is not None else ""
    print(f"checkpoint: {result.path} ({result.step} steps{val}); run it with planner=diffusion_policy "
          f"planner.policy_checkpoint={result.path}")
    return 0
