"""Files shipped inside the package: trained priors and reward models (safetensors + JSON).

    ASSETS / "go2_walk"                 the Go2 walking prior (a checkpoint folder)
    REWARD_MODELS / "base_height"       a trained reward model folder
"""

from pathlib import Path

ASSETS = Path(__file__).resolve().parent
REWARD_MODELS = ASSETS / "reward_models"
