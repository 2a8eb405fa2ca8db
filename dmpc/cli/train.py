"""`dmpc train`: fit the trajectory-diffusion prior on a dataset; every TrainConfig field is a flag.

Under ``torchrun --nproc_per_node=N -m dmpc train ...`` the run is data-parallel (dmpc.apps.distributed);
rank 0 prints, the other ranks exit quietly with the same code.
"""

from __future__ import annotations

import argparse

from dmpc.cli import command
from dmpc.cli.flags import config_flags, config_values


def _args(p: argparse.ArgumentParser) -> None:
    from dmpc.apps.train import TrainConfig

    config_flags(p, TrainConfig)


@command("train", "train the diffusion prior on a dataset (x0 loss, EMA, resumable)", _args)
def _train(args: argparse.Namespace) -> int:
    from dmpc.apps.distributed import is_main_process, quiet_errors_off_main
    from dmpc.apps.train import TrainConfig, parse_train_config, train

    with quiet_errors_off_main():
        cfg = parse_train_config(config_values(args, TrainConfig), source="dmpc train")
        path = train(cfg)
    if is_main_process():
        print(f"checkpoint: {path}")
    return 0
