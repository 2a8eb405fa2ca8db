"""Hydra composition of task YAMLs.

A task file's defaults list may pull snippets from four places, searched in this order:

1. the task file's own folder (other tasks: ``- walk``),
2. the folder above it (a repo's ``rewards/`` and ``constraints/`` groups:
   ``- /rewards@rewards.energy: energy``),
3. the current working directory,
4. configs packaged inside dmpc (``pkg://dmpc.conf``: ``base``, ``planner/*``, ``robot/*``), so an
   installed dmpc composes tasks written anywhere.

``key=value`` overrides follow Hydra's grammar (``+key=value`` adds a key, ``~key`` deletes one).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dmpc.errors import DmpcError

PACKAGE_SEARCHPATH = "pkg://dmpc.conf"


def search_path(task_file: Path) -> list[str]:
    """The Hydra search path for ``task_file`` (see the module docstring)."""
    folder = task_file.resolve().parent
    paths = [folder, folder.parent, Path.cwd().resolve()]
    seen: list[str] = []
    for p in paths:
        uri = f"file://{p}"
        if uri not in seen:
            seen.append(uri)
    seen.append(PACKAGE_SEARCHPATH)
    return seen


def searchpath_override(task_file: Path) -> str:
    return "hydra.searchpath=[" + ",".join(search_path(task_file)) + "]"


def check_task_file(task_file: str | Path) -> Path:
    path = Path(task_file)
    if path.suffix not in (".yaml", ".yml"):
        raise DmpcError(f"task file must be a .yaml file: {task_file}")
    if not path.is_file():
        raise DmpcError(f"task file not found: {task_file}")
    return path.resolve()


def compose_task(task_file: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """Compose ``task_file`` with ``overrides``; return the resolved plain dict (no ``hydra`` key)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    path = check_task_file(task_file)
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(path.parent), version_base="1.3"):
            cfg = compose(config_name=path.stem, overrides=[*overrides, searchpath_override(path)])
            data = OmegaConf.to_container(cfg, resolve=True)
    except DmpcError:
        raise
    except Exception as exc:  # Hydra/OmegaConf raise many types; all mean "bad task or override"
        raise DmpcError(f"{path.name}: {hydra_message(exc)}") from None
    assert isinstance(data, dict)
    data.pop("hydra", None)
    return data


def hydra_message(exc: BaseException) -> str:
    """Hydra's errors span lines and chain causes; keep the informative first line of each."""
    parts: list[str] = []
    cur: BaseException | None = exc
    while cur is not None and len(parts) < 3:
        text = str(cur).strip().splitlines()
        line = next((t.strip() for t in text if t.strip()), type(cur).__name__)
        if line not in parts:
            parts.append(line)
        cur = cur.__cause__ or cur.__context__
    return ": ".join(parts)
