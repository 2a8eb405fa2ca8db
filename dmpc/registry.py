"""Registry of reward terms and constraint sets, and the loaders that fill it.

A term is registered by decorator::

    @register_reward("joint_posture_l2")
    def joint_posture_l2(traj: Trajectory, *, target: float | list[float] = 0.0) -> torch.Tensor:
        '''Rewards joint positions near a target posture; returns (B,).'''

Everything after the first positional argument must be keyword-only and type-annotated: those
are the term's parameters, validated (pydantic) when the task loads. A reward may also be a
class whose ``__init__(self, ctx, *, ...)`` takes the parameters and whose ``__call__(traj)``
returns (B,): that is how stateful terms (a neural reward model) keep their weights.
A constraint is a function ``(ctx: BuildContext, *, ...) -> ConstraintSet``.

Terms come from three places: dmpc's built-in modules, the entry-point groups ``dmpc.rewards``
and ``dmpc.constraints`` of any installed package, and a task's ``plugins:`` list (a dotted module
name or a path to a .py file; one file reached twice registers once).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import inspect
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_type_hints

import pydantic

from dmpc.errors import DmpcError, unknown

TermKind = Literal["reward", "constraint"]
ENTRY_POINT_GROUPS: dict[TermKind, str] = {"reward": "dmpc.rewards", "constraint": "dmpc.constraints"}
BUILTIN_MODULES = ("dmpc.rewards", "dmpc.constraints")


@dataclass(frozen=True)
class BuildContext:
    """What a term may know when it is built: the layout, the trajectory length and the time step.

    ``length`` is L, the rows of the trajectories the term will read (the current state and H
    planned steps); ``horizon`` is H = L - 1, as in ``planner.horizon``.
    """

    layout: Any  # dmpc.layout.Layout (Any avoids an import cycle for plugin authors' type checkers)
    length: int
    dt: float
    device: str = "cpu"

    @property
    def horizon(self) -> int:
        """H = L - 1: the planned steps after the current one (``planner.horizon``)."""
        return self.length - 1


@dataclass(frozen=True)
class TermInfo:
    """A registered term: its callable, the pydantic model of its parameters, and its doc line."""

    name: str
    kind: TermKind
    obj: Callable[..., Any]
    params: type[pydantic.BaseModel]
    source: str

    @property
    def doc(self) -> str:
        text = inspect.getdoc(self.obj) or ""
        return text.strip().splitlines()[0] if text.strip() else ""

    @property
    def is_class(self) -> bool:
        return inspect.isclass(self.obj)

    def validate(self, params: dict[str, Any], where: str) -> pydantic.BaseModel:
        """Check ``params`` against the signature; errors name the YAML key path ``where``."""
        try:
            return self.params.model_validate(params)
        except pydantic.ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"])
            if err["type"] == "extra_forbidden":
                valid = ", ".join(self.params.model_fields) or "(none)"
                raise DmpcError(f"{where}.{loc}: unknown parameter of '{self.name}'; valid: {valid}") from None
            raise DmpcError(f"{where}.{loc}: {err['msg']}") from None

    def bind(self, ctx: BuildContext, params: dict[str, Any], where: str) -> Callable[..., Any]:
        """Validate ``params`` and return a ready term: ``traj -> (B,)`` or a ConstraintSet."""
        values = dict(self.validate(params, where))
        if self.kind == "constraint" or self.is_class:
            try:
                built = self.obj(ctx, **values)
            except DmpcError as exc:
                raise DmpcError(f"{where}: {exc}") from None
            except Exception as exc:  # a plugin's bug: one line naming the key, not a traceback
                raise DmpcError(f"{where}: building '{self.name}' raised {type(exc).__name__}: {exc}") from None
            if self.kind == "constraint" and not (callable(getattr(built, "project", None))
                                                   and callable(getattr(built, "violation", None))):
                raise DmpcError(f"{where}: constraint '{self.name}' returned {type(built).__name__}, not a "
                                f"ConstraintSet (with project() and violation())")
            if self.kind == "reward" and not callable(built):
                raise DmpcError(f"{where}: reward '{self.name}' built a {type(built).__name__} that is not callable")
            return built
        fn = self.obj

        def term(traj: Any) -> Any:
            return fn(traj, **values)

        term.__name__ = self.name
        return term

    def describe_params(self) -> list[tuple[str, str, str]]:
        """(name, type, default) for every parameter, for `dmpc plugins`."""
        rows = []
        for pname, finfo in self.params.model_fields.items():
            ann = finfo.annotation
            tname = getattr(ann, "__name__", None) or str(ann).replace("typing.", "")
            default = "required" if finfo.is_required() else repr(finfo.default)
            rows.append((pname, tname, default))
        return rows


_REGISTRY: dict[TermKind, dict[str, TermInfo]] = {"reward": {}, "constraint": {}}
_LOADED_PLUGIN_FILES: set[Path] = set()
_builtins_loaded = False
_entry_points_loaded = False


def _params_model(name: str, obj: Callable[..., Any], skip: int) -> type[pydantic.BaseModel]:
    """Build a pydantic model from the keyword-only parameters of ``obj`` (or its __init__)."""
    target = obj.__init__ if inspect.isclass(obj) else obj
    sig = inspect.signature(target)
    hints = get_type_hints(target)
    positional = [p for p in sig.parameters.values()
                  if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if len(positional) != skip:
        raise TypeError(f"term '{name}': expected {skip} positional argument(s) before the '*', "
                        f"got {[p.name for p in positional]}")
    fields: dict[str, Any] = {}
    for p in sig.parameters.values():
        if p.kind != p.KEYWORD_ONLY:
            continue
        if p.name not in hints:
            raise TypeError(f"term '{name}': parameter '{p.name}' needs a type annotation")
        default = ... if p.default is inspect.Parameter.empty else p.default
        fields[p.name] = (hints[p.name], default)
    config = pydantic.ConfigDict(extra="forbid", arbitrary_types_allowed=True)
    return pydantic.create_model(f"{name}_params", __config__=config, **fields)


def _register(kind: TermKind, name: str, obj: Callable[..., Any]) -> Callable[..., Any]:
    skip = 2 if inspect.isclass(obj) else 1  # (self, ctx) for classes, (traj,) or (ctx,) for functions
    info = TermInfo(name=name, kind=kind, obj=obj, params=_params_model(name, obj, skip),
                    source=getattr(obj, "__module__", "?"))
    existing = _REGISTRY[kind].get(name)
    if existing is not None and existing.obj is not obj:
        same_def = (getattr(existing.obj, "__qualname__", None) == getattr(obj, "__qualname__", None)
                    and existing.source == info.source)
        if not same_def:
            raise DmpcError(f"{kind} '{name}' is registered twice ({existing.source} and {info.source})")
    _REGISTRY[kind][name] = info
    return obj


def register_reward(name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: register a reward term (function or class) under ``name``."""
    return lambda obj: _register("reward", name, obj)


def register_constraint(name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: register a constraint-set builder under ``name``."""
    return lambda obj: _register("constraint", name, obj)


# -- loading ---------------------------------------------------------------------------------
def load_builtins() -> None:
    global _builtins_loaded
    if not _builtins_loaded:
        for mod in BUILTIN_MODULES:
            importlib.import_module(mod)
        _builtins_loaded = True


def load_entry_points() -> None:
    """Import every module named in the ``dmpc.rewards`` / ``dmpc.constraints`` entry-point groups."""
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for group in ENTRY_POINT_GROUPS.values():
        for ep in importlib.metadata.entry_points(group=group):
            try:
                ep.load()
            except Exception as exc:  # a broken third-party package must not hide the others
                raise DmpcError(f"entry point '{ep.name}' ({ep.value}) in group {group} failed: {exc}") from None


def load_plugin(spec: str, base_dir: Path | None = None) -> None:
    """Import a plugin given as a dotted module name or a path to a .py file (once per file)."""
    if not isinstance(spec, str) or not spec or "\x00" in spec:
        raise DmpcError(f"plugins: {spec!r} is not a module name or a file path")
    looks_like_path = spec.endswith(".py") or "/" in spec or "\\" in spec
    if looks_like_path:
        from dmpc.io.files import user_path

        path = user_path(spec, "plugins")
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        path = path.resolve()
        if not path.is_file():
            where = f" (relative to {base_dir})" if base_dir is not None and not Path(spec).is_absolute() else ""
            raise DmpcError(f"plugins: file not found: {spec}{where}")
        if path in _LOADED_PLUGIN_FILES or _module_file_loaded(path):
            return
        mod_name = f"dmpc_plugin_{abs(hash(str(path))):x}"
        module_spec = importlib.util.spec_from_file_location(mod_name, path)
        assert module_spec is not None and module_spec.loader is not None
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[mod_name] = module
        _LOADED_PLUGIN_FILES.add(path)
        try:
            module_spec.loader.exec_module(module)
        except DmpcError:
            raise
        except Exception as exc:
            raise DmpcError(f"plugins: {spec} failed to import: {type(exc).__name__}: {exc}") from None
        return
    try:
        found = importlib.util.find_spec(spec)
    except (ImportError, ValueError):
        found = None
    if found is None:
        raise DmpcError(f"plugins: no module named '{spec}' (give a dotted module name or a .py path)")
    if found.origin and Path(found.origin).resolve() in _LOADED_PLUGIN_FILES:
        return
    try:
        module = importlib.import_module(spec)
    except DmpcError:
        raise
    except Exception as exc:
        raise DmpcError(f"plugins: {spec} failed to import: {type(exc).__name__}: {exc}") from None
    if getattr(module, "__file__", None):
        _LOADED_PLUGIN_FILES.add(Path(module.__file__).resolve())


def _module_file_loaded(path: Path) -> bool:
    for mod in list(sys.modules.values()):
        f = getattr(mod, "__file__", None)
        if f and Path(f).resolve() == path:
            return True
    return False


def load_all(plugins: list[str] | None = None, base_dir: Path | None = None) -> None:
    """Built-ins, entry points, then the task's plugins."""
    load_builtins()
    load_entry_points()
    for spec in plugins or []:
        load_plugin(spec, base_dir)


def get(kind: TermKind, name: str) -> TermInfo:
    try:
        return _REGISTRY[kind][name]
    except KeyError:
        raise unknown(f"{kind} term", name, _REGISTRY[kind]) from None


def all_terms(kind: TermKind) -> dict[str, TermInfo]:
    return dict(sorted(_REGISTRY[kind].items()))
