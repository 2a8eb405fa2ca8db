"""Hydra composition of task YAMLs.

A task file's defaults list may pull snippets from four places, searched in this order:

1. the task file's own folder (other tasks: ``- walk``),
2. the folder above it (a repo's ``rewards/`` and ``constraints/`` groups:
   ``- /rewards@rewards.energy: energy``),
3. the current working directory,
4. configs packaged inside dmpc (``pkg://dmpc.conf``: ``base``, ``planner/*``, the ``rewards/*`` and
   ``constraints/*`` snippets), and the packaged tasks (``pkg://dmpc.conf/tasks``: ``- walk``), so
   a task written in any folder composes the shipped ones. The repository's ``tasks/``,
   ``rewards/`` and ``constraints/`` are links to those packaged folders.

A packaged task can also be named without a path: ``dmpc run walk``.

``key=value`` overrides follow Hydra's grammar (``+key=value`` adds a key, ``~key`` deletes one).
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path
from typing import Any

from dmpc.errors import DmpcError

PACKAGE_SEARCHPATH = "pkg://dmpc.conf"
PACKAGE_TASKS = "pkg://dmpc.conf/tasks"
PACKAGE_DIR = Path(__file__).resolve().parent / "conf"
PACKAGE_TASK_DIR = PACKAGE_DIR / "tasks"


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
    seen.append(PACKAGE_TASKS)
    return seen


def searchpath_override(task_file: Path) -> str:
    return "hydra.searchpath=[" + ",".join(search_path(task_file)) + "]"


def packaged_tasks() -> list[str]:
    """The names of the tasks shipped inside dmpc (``dmpc run walk`` runs ``dmpc/conf/tasks/walk.yaml``)."""
    return sorted(p.stem for p in PACKAGE_TASK_DIR.glob("*.yaml"))


def check_task_file(task_file: str | Path) -> Path:
    """The task file to compose: a path to a .yaml file, or the bare name of a packaged task."""
    path = Path(task_file)
    if path.suffix not in (".yaml", ".yml"):
        packaged = PACKAGE_TASK_DIR / f"{path.name}.yaml"
        if path.name == str(task_file) and packaged.is_file() and not path.exists():
            return packaged.resolve()
        raise DmpcError(f"task file must be a .yaml file or a packaged task name "
                        f"({', '.join(packaged_tasks())}): {task_file}")
    if not path.is_file():
        raise DmpcError(f"task file not found: {task_file}")
    return path.resolve()


def search_folders(task_file: Path) -> list[Path]:
    """:func:`search_path` as folders on disk (the packaged entries resolved to dmpc/conf)."""
    packaged = {PACKAGE_SEARCHPATH: PACKAGE_DIR, PACKAGE_TASKS: PACKAGE_TASK_DIR}
    return [packaged.get(p) or Path(p.removeprefix("file://")) for p in search_path(task_file)]


def _searched(task_file: Path) -> str:
    """The folders a defaults entry was looked for in, for the error of a missing one."""
    return "searched: " + ", ".join(str(f) for f in search_folders(task_file))


def _choices(message: str, task_file: Path) -> str:
    """``; rewards/ has: a, b, c`` for a missing ``rewards/x``, listing every searched folder's snippets."""
    found = re.search(r"Could not (?:find|load) '([^']+)'", message)
    if not found or "/" not in found.group(1):
        return ""
    group = found.group(1).rsplit("/", 1)[0].lstrip("/")
    names = sorted({f.stem for d in search_folders(task_file) for f in (d / group).glob("*.yaml")})
    return f"; {group}/ has: {', '.join(names)}" if names else ""


# -- security: a task file configures dmpc, never Hydra -------------------------------------------
# Hydra instantiates objects named in its own config (callbacks, launcher, sweeper, logging
# handlers), so a task's ``hydra:`` block would be code execution. A task may not touch that node;
# the command line may choose a launcher and set its plain parameters.
ALLOWED_RESOLVERS = frozenset({"oc.select", "oc.dict.keys", "oc.dict.values", "oc.create", "oc.decode",
                               "oc.deprecated"})
MACHINE_RESOLVERS = frozenset({"oc.env", "hydra", "now"})  # read the machine: only with allow_env
_HYDRA_VOLATILE = ("job.config_name", "job.name", "job.override_dirname", "job.id", "job.num", "searchpath",
                   "runtime", "overrides")
_RESOLVER = re.compile(r"\$\{\s*([A-Za-z_][\w.\-]*)\s*:")


def _add_or_set(override: str) -> str:
    """``a.b=v`` -> ``++a.b=v``: a dotted key is set whether or not the task has it yet (free-form
    sections such as ``rewards.X.params`` or ``run.weight_schedule`` would otherwise need ``+``); a
    misspelled key is then refused by validation, which lists the valid ones. Group choices
    (``planner=config_A``), ``+``/``~`` overrides and Hydra's own keys are left as they are."""
    if override.startswith(("+", "~")) or "=" not in override:
        return override
    key = override.split("=", 1)[0]
    if "." not in key or "/" in key or "@" in key or key.startswith("hydra"):
        return override
    return "++" + override


def split_overrides(overrides: list[str] | tuple[str, ...]) -> tuple[list[str], list[str]]:
    """(task overrides, hydra overrides); a hydra override other than the launcher's is refused."""
    task, hydra_ov = [], []
    for o in overrides:
        key = o.lstrip("+~").split("=", 1)[0].strip()
        if key != "hydra" and not key.startswith(("hydra.", "hydra/")):
            task.append(o)
            continue
        plain = o.split("=", 1)[0].strip()
        param = key[len("hydra.launcher."):] if key.startswith("hydra.launcher.") else ""
        if (plain == "hydra/launcher" and "=" in o) or (param and not param.startswith("_") and "." not in param
                                                         and "=" in o and not plain.startswith(("+", "~"))):
            hydra_ov.append(o)
            continue
        raise DmpcError(f"overrides: '{o}': Hydra's own settings cannot be changed from dmpc; only "
                        f"hydra/launcher=NAME and hydra.launcher.KEY=VALUE are allowed")
    return task, hydra_ov


@lru_cache(maxsize=16)
def _reference_hydra(hydra_overrides: tuple[str, ...]) -> dict[str, Any]:
    """Hydra's own config node for an empty primary config and ``hydra_overrides`` (what a task may not change)."""
    import tempfile

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "dmpc_empty.yaml").write_text("{}\n")
        GlobalHydra.instance().clear()
        try:
            with initialize_config_dir(config_dir=tmp, version_base="1.3"):
                cfg = compose(config_name="dmpc_empty", overrides=list(hydra_overrides), return_hydra_config=True)
        except Exception as exc:
            raise DmpcError(f"overrides: {hydra_message(exc)}") from None
        finally:
            GlobalHydra.instance().clear()
    node = OmegaConf.to_container(cfg.hydra, resolve=False)
    assert isinstance(node, dict)
    return _strip_volatile(node)


def _strip_volatile(node: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in node.items() if k not in ("searchpath", "runtime", "overrides")}
    out["job"] = {k: v for k, v in dict(out.get("job") or {}).items()
                  if f"job.{k}" not in _HYDRA_VOLATILE}
    return out


def _first_difference(a: Any, b: Any, path: str) -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                return f"{path}.{k}"
            found = _first_difference(a[k], b[k], f"{path}.{k}")
            if found:
                return found
        return None
    return None if a == b else path


def _refuse_hydra_block(task_hydra: dict[str, Any], hydra_overrides: list[str], name: str) -> None:
    """A task (or a snippet it composes) that sets anything under ``hydra`` is refused."""
    where = _first_difference(_strip_volatile(task_hydra), _reference_hydra(tuple(hydra_overrides)), "hydra")
    if where is not None:
        _refuse(name, where)


def _prescan(path: Path) -> None:
    """Refuse a top-level ``hydra:`` key or an ``override hydra/...`` default in the task file itself, before
    Hydra composes it (a structured Hydra node may fail to compose with a less helpful message)."""
    import yaml

    try:
        raw = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, OSError, UnicodeDecodeError):
        return  # composition reports it
    if not isinstance(raw, dict):
        return
    if "hydra" in raw:
        _refuse(path.name, "hydra")
    for entry in raw.get("defaults") or []:
        keys = list(entry) if isinstance(entry, dict) else [entry] if isinstance(entry, str) else []
        for key in keys:
            text = str(key).strip()
            if text.startswith(("hydra/", "override hydra", "/hydra")):
                _refuse(path.name, f"defaults: {text}")


def _refuse(name: str, where: str) -> None:
    raise DmpcError(f"{name}: {where}: a task may not configure Hydra (its callbacks, launcher, sweeper and "
                    f"logging would run code); remove the 'hydra:' block or the 'override hydra/...' default "
                    f"and pass hydra/launcher=NAME on the command line")


def _check_resolvers(node: Any, path: str, allow_env: bool, name: str) -> None:
    """Refuse interpolations that call a resolver outside the safe set (``oc.env`` etc. unless ``allow_env``)."""
    if isinstance(node, dict):
        for k, v in node.items():
            _check_resolvers(v, f"{path}.{k}" if path else str(k), allow_env, name)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _check_resolvers(v, f"{path}[{i}]", allow_env, name)
    elif isinstance(node, str) and "${" in node:
        for resolver in _RESOLVER.findall(node):
            if resolver in ALLOWED_RESOLVERS or (allow_env and resolver in MACHINE_RESOLVERS):
                continue
            hint = " (pass --allow-env to let a task read the environment)" if resolver in MACHINE_RESOLVERS else ""
            raise DmpcError(f"{name}: {path or '(top level)'}: resolver '{resolver}' is not allowed in a task; "
                            f"allowed: {', '.join(sorted(ALLOWED_RESOLVERS))}{hint}")


def compose_task(task_file: str | Path, overrides: list[str] | tuple[str, ...] = (), *,
                 allow_env: bool = False) -> dict[str, Any]:
    """Compose ``task_file`` with ``overrides``; return the resolved plain dict (no ``hydra`` key).

    Refused, each with a one-line DmpcError: anything the task sets under ``hydra`` (callbacks,
    launcher, sweeper, logging: Hydra would instantiate them), a hydra override other than the
    launcher's, and resolvers that read the machine (``oc.env``, ``hydra:``, ``now:``) unless
    ``allow_env``.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf, open_dict

    path = check_task_file(task_file)
    _, hydra_overrides = split_overrides(overrides)
    overrides = [_add_or_set(o) for o in overrides]
    _prescan(path)
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(path.parent), version_base="1.3"):
            cfg = compose(config_name=path.stem, overrides=[*overrides, searchpath_override(path)],
                          return_hydra_config=True)
        raw = OmegaConf.to_container(cfg, resolve=False)
    except DmpcError:
        raise
    except RecursionError:
        cycle = defaults_cycle(path)
        raise DmpcError(f"{path.name}: defaults: a cycle: {cycle}" if cycle else
                        f"{path.name}: defaults nest too deep (a cycle?)") from None
    except Exception as exc:  # Hydra/OmegaConf raise many types; all mean "bad task or override"
        located = yaml_message(exc)
        message = hydra_message(exc)
        if "Could not find" in message or "Could not load" in message:
            message = f"{message} ({_searched(path)}{_choices(message, path)})"
        raise DmpcError(located or f"{path.name}: {_with_hint(message, exc)}") from None
    finally:
        GlobalHydra.instance().clear()
    assert isinstance(raw, dict)
    _refuse_hydra_block(dict(raw.pop("hydra", None) or {}), hydra_overrides, path.name)
    _check_resolvers(raw, "", allow_env, path.name)
    try:
        with open_dict(cfg):
            del cfg["hydra"]
        data = OmegaConf.to_container(cfg, resolve=True)
    except Exception as exc:
        raise DmpcError(f"{path.name}: {hydra_message(exc)}") from None
    assert isinstance(data, dict)
    return data


def yaml_message(exc: BaseException) -> str | None:
    """``file:line:column: problem (context)`` of a YAML error anywhere in the exception chain, or None."""
    cur: BaseException | None = exc
    while cur is not None:
        mark = getattr(cur, "problem_mark", None)
        if mark is not None and getattr(cur, "problem", None):
            context = getattr(cur, "context", None)
            name = Path(str(mark.name)).name if mark.name else "<yaml>"
            extra = f" ({context})" if context else ""
            return f"{name}:{mark.line + 1}:{mark.column + 1}: {cur.problem}{extra}"
        cur = cur.__cause__ or cur.__context__
    return None


def defaults_cycle(task_file: Path) -> str | None:
    """The first cycle of a task's ``defaults`` among the task files of its folder (``a -> b -> a``), or None."""
    import yaml

    def deps(path: Path) -> list[Path]:
        try:
            raw = yaml.safe_load(path.read_text()) or {}
        except (yaml.YAMLError, OSError):
            return []
        out = []
        for entry in (raw.get("defaults") or []) if isinstance(raw, dict) else []:
            name = entry if isinstance(entry, str) else None
            if name and not name.startswith(("/", "_")) and (path.parent / f"{name}.yaml").is_file():
                out.append(path.parent / f"{name}.yaml")
        return out

    def walk(path: Path, stack: list[Path]) -> list[Path] | None:
        if path in stack:
            return [*stack[stack.index(path):], path]
        for nxt in deps(path):
            found = walk(nxt, [*stack, path])
            if found:
                return found
        return None

    cycle = walk(task_file, [])
    return " -> ".join(p.name for p in cycle) if cycle else None


def _with_hint(message: str, exc: BaseException) -> str:
    """Hydra's "To append to your config use +key=value" hint, kept when it is in the chain."""
    text = "\n".join(str(e) for e in _chain(exc))
    for line in text.splitlines():
        if "To append to your config use" in line and line.strip() not in message:
            return f"{message} ({line.strip()}: the key is not in the task yet)"
    return message


def _chain(exc: BaseException) -> list[BaseException]:
    out, cur = [], exc
    while cur is not None and len(out) < 8:
        out.append(cur)
        cur = cur.__cause__ or cur.__context__
    return out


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
