"""Resume-state config checks: a changed field refuses, a field added since the save (at its default) does not."""

from __future__ import annotations

from pathlib import Path

import pytest

from dmpc.apps.finetune import RESUME_FREE_FIELDS, FinetuneConfig
from dmpc.errors import DmpcError
from dmpc.io.run_state import check_same_config


def _saved(cfg: FinetuneConfig, drop: str | None = None) -> dict[str, object]:
    config = cfg.model_dump(mode="json")
    if drop is not None:
        config.pop(drop)  # as written by a version that did not have the field yet
    return {"config": config, "config_sha256": "an older version's hash"}


def test_a_field_added_since_the_save_resumes_at_its_default_only(tmp_path: Path) -> None:
    cfg = FinetuneConfig(checkpoint="prior", out=str(tmp_path))
    defaults = FinetuneConfig.json_defaults()
    assert defaults["command_bins"] == 0 and defaults["overrides"] == [] and "checkpoint" in defaults
    check_same_config(_saved(cfg, "command_bins"), cfg.model_dump(mode="json"), cfg.sha256(), RESUME_FREE_FIELDS,
                      tmp_path, defaults=defaults)
    changed = FinetuneConfig(checkpoint="prior", out=str(tmp_path), command_bins=3)
    with pytest.raises(DmpcError, match=r"command_bins \(0 saved, 3 now\)"):
        check_same_config(_saved(cfg, "command_bins"), changed.model_dump(mode="json"), changed.sha256(),
                          RESUME_FREE_FIELDS, tmp_path, defaults=defaults)
    with pytest.raises(DmpcError, match=r"command_bins \(None saved, 0 now\)"):  # without defaults: refused
        check_same_config(_saved(cfg, "command_bins"), cfg.model_dump(mode="json"), cfg.sha256(), RESUME_FREE_FIELDS,
                          tmp_path)
    lr = FinetuneConfig(checkpoint="prior", out=str(tmp_path), lr=3e-4)
    with pytest.raises(DmpcError, match=r"lr \(0.0001 saved, 0.0003 now\)"):
        check_same_config(_saved(cfg), lr.model_dump(mode="json"), lr.sha256(), RESUME_FREE_FIELDS, tmp_path,
                          defaults=defaults)
    # a free field (iterations) may differ
    more = FinetuneConfig(checkpoint="prior", out=str(tmp_path), iterations=50)
    check_same_config(_saved(cfg), more.model_dump(mode="json"), more.sha256(), RESUME_FREE_FIELDS, tmp_path,
                      defaults=defaults)
