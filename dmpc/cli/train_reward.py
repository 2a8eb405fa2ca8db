"""`dmpc train-reward`: fit a neural reward model f(tau_k, k) on a dataset; every RewardModelConfig field is a flag.

Under ``torchrun --nproc_per_node=N -m dmpc train-reward ...`` the fit is data-parallel; rank 0 writes and prints.
"""

from __future__ import annotations

import argparse

from dmpc.cli import command
from dmpc.cli.flags import config_flags, config_values


def _args(p: argparse.ArgumentParser) -> None:
    from dmpc.apps.train_reward import RewardModelConfig

    config_flags(p, RewardModelConfig)


@command("train-reward", "train a neural reward model f(tau_k, k) on dataset labels (base height, energy, "
                         "foot clearance)", _args)
def _train_reward(args: argparse.Namespace) -> int:
    from dmpc.apps.distributed import is_main_process, quiet_errors_off_main
    from dmpc.apps.train_reward import RewardModelConfig, format_metrics, train_reward_model
    from dmpc.io.reward_model import load_reward_model

    with quiet_errors_off_main():
        cfg = RewardModelConfig(**config_values(args, RewardModelConfig))
        path = train_reward_model(cfg)
    if not is_main_process():  # rank 0 reports (under torchrun)
        return 0
    if not cfg.progress:
        loaded = load_reward_model(path)
        print(format_metrics(cfg.label, loaded.metrics, str(loaded.meta.get("label", {}).get("units", ""))))
    print(f"reward model: {path}")
    return 0
