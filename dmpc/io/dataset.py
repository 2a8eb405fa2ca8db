"""Episode datasets: an append-only, kill-safe HDF5 episode store, and its Minari export.

Format decision
---------------
The store is our own HDF5 file, not a Minari dataset; :func:`export_minari` converts it to one
(``minari.create_dataset_from_buffers``) when a Farama-standard copy is wanted. Why:

* **Interrupt safety.** Minari 0.5.4 can append (``MinariStorage.update_episodes`` opens its HDF5
  file in ``"a"`` mode), but it keeps the episode count in a separate ``metadata.json`` that it
  rewrites in place (``open(..., "w")`` then ``json.dump``) after every append. Measured here:
  SIGKILL at random times while appending 1000-step episodes left ``metadata.json`` empty, i.e. the
  whole dataset unloadable (``JSONDecodeError``), in 6 of 45 kills. A kill mid-episode also leaves a
  half-written ``episode_N`` group that Minari has no way to recognise; the next append numbers
  itself from ``len(file.keys())`` and the half group becomes a readable-but-broken episode.
  Here, each episode group gets the attribute ``complete=True`` only after all its arrays are
  written, then the file is flushed and fsynced; readers ignore groups without the mark, and a
  writer opened with ``mode="resume"`` deletes them. Measured: 120 SIGKILLs of a writer appending
  non-stop (file held open, flush per episode, HDF5 2.0 default file format) never left an
  unreadable file. (Do not switch to ``libver="latest"``: its superblock keeps a "file is open for
  writing" flag, and every one of 30 killed writers left a file that refuses to open without
  ``h5clear``.)
* **Resumable.** Each episode records ``spec_index`` (its position in the collector's deterministic
  spec list), so a resumed collection skips what is already there.
* **The dmpc Layout lives beside the data**, as JSON in a root attribute, with the env config;
  writing into a file that holds another layout is refused.
* **Fast windows.** Training draws windows of L = H + 1 steps. :class:`Dataset` concatenates every
  episode's ``[state, action]`` rows once (float32, ~0.2 KB per step for the Go2) and gathers any
  set of windows with one fancy-indexing operation, no per-window HDF5 reads.
* One file (not Minari's directory + id + ``MINARI_DATASETS_PATH`` registry), so ``dmpc collect
  --out data.h5`` names exactly one thing.

File layout (version 1)
-----------------------
Root attributes: ``format="dmpc.episodes"``, ``format_version=1``, ``layout`` (Layout JSON),
``env_config`` (JSON), ``meta`` (JSON: who wrote it and with which options), optional datasets
``action_low``/``action_high``.

``/episodes/ep_000000``, ``ep_000001``, ... each holding (T = the episode's number of steps):

==================  ================  ==========================================================
``observations``    (T+1, O) or (T,O) what the env returned; row t is the observation a_t answers
``actions``         (T, a)            what was sent to ``env.step``
``rewards``         (T,)              env rewards
``terminations``    (T,) bool
``truncations``     (T,) bool
``state``           (T+1, S) or (T,S) planner state vectors (the Layout's state fields, in order);
                                      row T, when present, is the state after the last step
``action``          (T, A)            planner actions (the Layout's action fields); row t = a_t as
                                      the env applied it (clipped)
``commands``        (T, c), optional  the command in effect when a_t was chosen
``labels/<name>``   (T+1, ...) or (T, ...)  privileged per-time-point values (``info[name]``):
                                      row t belongs to the same time point as ``state[t]``
==================  ================  ==========================================================

Episode attributes: ``complete`` (written last), ``index``, ``length`` (T), ``spec_index``, ``seed``,
``terminated``, ``truncated``, ``params`` (JSON: the episode's randomization sample and demonstrator
parameters) and ``spec`` (JSON: the episode spec it was run from).

Window rows: step t of an episode is ``concat`` in Layout order of ``state[t]`` and ``action[t]``,
t = 0 .. T-1; a window of length L starting at t covers steps t .. t+L-1 and only windows that fit
inside one episode exist.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shutil
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np

from dmpc.closeable import Closeable
from dmpc.deprecation import length_was_horizon
from dmpc.errors import DmpcError
from dmpc.io.files import clean_stale_tmp, to_jsonable
from dmpc.layout import Layout

FORMAT = "dmpc.episodes"
FORMAT_VERSION = 1
EPISODES = "episodes"


# ----------------------------------------------------------------------------------------------
# JSON helpers


def _dumps(value: Any) -> str:
    return json.dumps(to_jsonable(value), sort_keys=True)


def first_difference(old: Any, new: Any, prefix: str = "") -> str | None:
    """Dotted key path of the first place where two JSON-like values differ (None when equal)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for key in sorted(set(old) | set(new)):
            sub = f"{prefix}.{key}" if prefix else str(key)
            if key not in old or key not in new:
                return sub
            found = first_difference(old[key], new[key], sub)
            if found is not None:
                return found
        return None
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for i, (a, b) in enumerate(zip(old, new, strict=True)):
            found = first_difference(a, b, f"{prefix}[{i}]")
            if found is not None:
                return found
        return None
    return None if old == new else (prefix or "(value)")


def _lookup(obj: Any, dotted: str) -> Any:
    cur = obj
    for part in dotted.replace("[", ".[").split("."):
        if not part:
            continue
        try:
            cur = cur[int(part[1:-1])] if part.startswith("[") else cur[part]
        except (KeyError, IndexError, TypeError):
            return "(missing)"
    return cur


# ----------------------------------------------------------------------------------------------
# one episode in memory


@dataclass
class Episode:
    """One episode's arrays, as a collector produces them and :meth:`DatasetWriter.add_episode` takes them.

    Shapes (T steps): ``actions``, ``rewards``, ``terminations``, ``truncations``, ``action``,
    ``commands`` have T rows; ``observations``, ``state`` and each label have T+1 rows (the last one
    is the time point after the final step) or T rows.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    state: np.ndarray
    action: np.ndarray
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    commands: np.ndarray | None = None
    params: dict[str, Any] = field(default_factory=dict)
    spec: dict[str, Any] = field(default_factory=dict)
    spec_index: int | None = None
    seed: int | None = None

    @property
    def length(self) -> int:
        return int(np.asarray(self.actions).shape[0])


def _check_rows(name: str, arr: np.ndarray, rows: Sequence[int], width: int | None = None) -> np.ndarray:
    if arr.ndim == 0 or arr.shape[0] not in rows:
        want = " or ".join(str(r) for r in rows)
        raise DmpcError(f"episode '{name}': expected {want} rows, got shape {arr.shape}")
    if width is not None and (arr.ndim != 2 or arr.shape[1] != width):
        raise DmpcError(f"episode '{name}': expected shape ({arr.shape[0]}, {width}), got {arr.shape}")
    return arr


def _validate(ep: Episode, layout: Layout) -> dict[str, np.ndarray]:
    """The episode's arrays, checked against each other and the layout, in their on-disk dtypes."""
    actions = np.asarray(ep.actions, dtype=np.float32)
    if actions.ndim == 1:
        actions = actions[:, None]
    t = actions.shape[0]
    if t < 1:
        raise DmpcError("episode 'actions': an episode needs at least one step")
    out: dict[str, np.ndarray] = {"actions": actions}
    obs = np.asarray(ep.observations, dtype=np.float32)
    out["observations"] = _check_rows("observations", obs if obs.ndim > 1 else obs[:, None], (t + 1, t))
    out["rewards"] = _check_rows("rewards", np.asarray(ep.rewards, dtype=np.float64).reshape(-1), (t,))
    out["terminations"] = _check_rows("terminations", np.asarray(ep.terminations, dtype=bool).reshape(-1), (t,))
    out["truncations"] = _check_rows("truncations", np.asarray(ep.truncations, dtype=bool).reshape(-1), (t,))
    out["state"] = _check_rows("state", np.asarray(ep.state, dtype=np.float32), (t + 1, t), layout.state_dim)
    out["action"] = _check_rows("action", np.asarray(ep.action, dtype=np.float32), (t,), layout.action_dim)
    for key in ("state", "action"):
        if not np.all(np.isfinite(out[key])):
            raise DmpcError(f"episode '{key}': contains NaN or inf")
    if ep.commands is not None:
        cmd = np.asarray(ep.commands, dtype=np.float32)
        out["commands"] = _check_rows("commands", cmd if cmd.ndim > 1 else cmd[:, None], (t,))
    for name, value in ep.labels.items():
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            raise DmpcError(f"episode 'labels.{name}': expected numbers, got dtype {arr.dtype}")
        if arr.dtype == np.float64:
            arr = arr.astype(np.float32)
        out[f"labels/{name}"] = _check_rows(f"labels.{name}", arr, (t + 1, t))
    return out


# ----------------------------------------------------------------------------------------------
# writing


def _complete_groups(f: h5py.File) -> list[tuple[int, h5py.Group]]:
    if EPISODES not in f:
        return []
    out = []
    for name, grp in f[EPISODES].items():
        if isinstance(grp, h5py.Group) and bool(grp.attrs.get("complete", False)):
            out.append((int(grp.attrs.get("index", name.rsplit("_", 1)[-1])), grp))
    out.sort(key=lambda x: x[0])
    return out


def _check_format(f: h5py.File, path: Path) -> None:
    if f.attrs.get("format") != FORMAT:
        raise DmpcError(f"{path}: not a dmpc episode dataset (no format='{FORMAT}' attribute)")
    version = int(f.attrs.get("format_version", -1))
    if version > FORMAT_VERSION:
        raise DmpcError(f"{path}: dataset format version {version} is newer than this dmpc ({FORMAT_VERSION})")


class DatasetWriter(Closeable):
    """Appends episodes to a dataset file; the only code that writes one.

    ``mode="create"`` makes a new file (an existing path is refused); ``mode="resume"`` opens an
    existing dataset for appending (or creates it when the path does not exist yet), deletes the
    incomplete episodes a killed writer left, and refuses a file whose layout or env config differ.
    Every :meth:`add_episode` is durable when it returns (flush + fsync). Use it as a context
    manager or call :meth:`close`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        layout: Layout,
        env_config: Mapping[str, Any] | None = None,
        mode: Literal["create", "resume"] = "create",
        *,
        meta: Mapping[str, Any] | None = None,
        action_bounds: tuple[Any, Any] | None = None,
        compression: str | None = None,
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
        self.layout = layout
        self.env_config = json.loads(_dumps(env_config or {}))
        self._compression = compression
        self._fsync = fsync
        self._file: h5py.File | None = None
        self.dropped = 0  # incomplete episodes (left by a killed writer) deleted when resuming
        if mode not in ("create", "resume"):
            raise DmpcError(f"dataset mode: expected 'create' or 'resume', got {mode!r}")
        exists = self.path.exists()
        if mode == "create" and exists:
            raise DmpcError(f"{self.path}: already exists; resume it or choose another path")
        if exists and self.path.is_dir():
            raise DmpcError(f"{self.path}: is a directory, expected a dataset file")
        if not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
        if exists:
            self._open_existing()
        else:
            self._create(meta, action_bounds)
        self._spec_indices = {
            int(g.attrs["spec_index"]) for _, g in _complete_groups(self.file) if int(g.attrs["spec_index"]) >= 0
        }
        self._next = max((i for i, _ in _complete_groups(self.file)), default=-1) + 1

    # -- opening ---------------------------------------------------------------------------------
    def _create(self, meta: Mapping[str, Any] | None, action_bounds: tuple[Any, Any] | None) -> None:
        """The file is made under a temporary name and renamed once its header is durable, so a kill
        while creating leaves either no file or a complete empty dataset (never a stub that resume and a
        rerun both refuse)."""
        clean_stale_tmp(self.path.parent, self.path.name)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            f = h5py.File(tmp, "w-")
        except OSError as exc:
            raise DmpcError(f"{self.path}: cannot create dataset file ({exc})") from None
        self._file = f
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["layout"] = self.layout.to_json()
        f.attrs["env_config"] = _dumps(self.env_config)
        f.attrs["meta"] = _dumps(dict(meta or {}))
        f.attrs["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        if action_bounds is not None:
            f.create_dataset("action_low", data=np.asarray(action_bounds[0], dtype=np.float32))
            f.create_dataset("action_high", data=np.asarray(action_bounds[1], dtype=np.float32))
        f.create_group(EPISODES)
        self._durable()
        try:
            os.replace(tmp, self.path)  # the open handle follows the file (POSIX)
        except OSError as exc:
            f.close()
            tmp.unlink(missing_ok=True)
            raise DmpcError(f"{self.path}: cannot create dataset file ({exc})") from None

    def _open_existing(self) -> None:
        try:
            f = h5py.File(self.path, "a")
        except OSError as exc:
            if "lock" in str(exc):
                raise DmpcError(f"{self.path}: another process has the dataset open for writing") from None
            raise DmpcError(f"{self.path}: cannot open as an HDF5 dataset ({exc})") from None
        self._file = f
        try:
            _check_format(f, self.path)
            stored = Layout.from_json(str(f.attrs["layout"]))
            if stored.to_dict() != self.layout.to_dict():
                raise DmpcError(
                    f"{self.path}: holds a dataset with another layout (fields {stored.names}, D={stored.dim}); "
                    f"this writer's layout has fields {self.layout.names}, D={self.layout.dim}"
                )
            old_cfg = json.loads(str(f.attrs.get("env_config", "{}")))
            key = first_difference(old_cfg, self.env_config)
            if key is not None:
                raise DmpcError(
                    f"{self.path}: env_config.{key} differs from the stored dataset's "
                    f"({_lookup(old_cfg, key)!r} stored, {_lookup(self.env_config, key)!r} now)"
                )
            if EPISODES not in f:
                f.create_group(EPISODES)
            self.dropped = self._drop_incomplete()
            self._durable()
        except BaseException:
            self.close()
            raise

    def _drop_incomplete(self) -> int:
        grp = self.file[EPISODES]
        bad = [n for n, g in grp.items() if not (isinstance(g, h5py.Group) and bool(g.attrs.get("complete", False)))]
        for name in bad:
            del grp[name]
        return len(bad)

    @property
    def file(self) -> h5py.File:
        if self._file is None:
            raise DmpcError(f"{self.path}: the dataset writer is closed")
        return self._file

    @property
    def meta(self) -> dict[str, Any]:
        return json.loads(str(self.file.attrs.get("meta", "{}")))

    def set_meta(self, meta: Mapping[str, Any]) -> None:
        self.file.attrs["meta"] = _dumps(dict(meta))
        self._durable()

    @property
    def spec_indices(self) -> set[int]:
        """Spec indices of the complete episodes in the file."""
        return set(self._spec_indices)

    def __len__(self) -> int:
        return len(_complete_groups(self.file))

    # -- writing ---------------------------------------------------------------------------------
    def add_episode(self, episode: Episode | None = None, **fields: Any) -> int:
        """Append one episode (an :class:`Episode` or its fields as keywords); returns its index.

        The episode is invisible to readers until its ``complete`` mark is written, which happens
        last; the file is flushed and fsynced before returning.
        """
        ep = episode if episode is not None else Episode(**fields)
        arrays = _validate(ep, self.layout)
        self._check_space(sum(a.nbytes for a in arrays.values()))
        index = self._next
        name = f"ep_{index:06d}"
        grp = self.file[EPISODES]
        if name in grp:  # only possible for an incomplete leftover; complete ones set _next past them
            del grp[name]
        g = grp.create_group(name)
        for key, arr in arrays.items():
            chunks = arr.ndim > 0 and arr.shape[0] > 0
            g.create_dataset(key, data=arr, compression=self._compression, chunks=True if chunks else None)
        spec_index = -1 if ep.spec_index is None else int(ep.spec_index)
        g.attrs["index"] = index
        g.attrs["length"] = ep.length
        g.attrs["spec_index"] = spec_index
        g.attrs["seed"] = -1 if ep.seed is None else int(ep.seed)
        g.attrs["terminated"] = bool(arrays["terminations"].any())
        g.attrs["truncated"] = bool(arrays["truncations"].any())
        g.attrs["params"] = _dumps(ep.params)
        g.attrs["spec"] = _dumps(ep.spec)
        self._durable()
        g.attrs["complete"] = True
        self._durable()
        self._next = index + 1
        if spec_index >= 0:
            self._spec_indices.add(spec_index)
        return index

    def _check_space(self, nbytes: int) -> None:
        """Refuse to write an episode the disk cannot hold (HDF5 may crash the process on a full disk;
        this keeps the file as it is and names the problem instead)."""
        try:
            free = shutil.disk_usage(self.path.parent).free
        except OSError:
            return
        if free < 2 * nbytes + (8 << 20):
            raise DmpcError(f"{self.path}: disk full ({free / 2**20:.1f} MiB free, an episode needs about "
                            f"{nbytes / 2**20:.1f} MiB); the {len(self)} episodes written stay readable")

    def _durable(self) -> None:
        f = self.file
        f.flush()
        if self._fsync:
            with contextlib.suppress(Exception):  # drivers without a file descriptor
                os.fsync(f.id.get_vfd_handle())

    def close(self) -> None:
        if self._file is not None:
            try:
                if self._file.id.valid:
                    self._file.flush()
                    self._file.close()
            finally:
                self._file = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


# ----------------------------------------------------------------------------------------------
# reading


@dataclass(frozen=True)
class EpisodeInfo:
    """What the dataset knows about one episode without loading its arrays."""

    position: int
    index: int
    name: str
    length: int
    spec_index: int
    seed: int
    terminated: bool
    truncated: bool
    params: dict[str, Any]
    spec: dict[str, Any]
    labels: tuple[str, ...]


class Dataset:
    """Read-only view of a dataset file: metadata, episodes, and windows for training.

    ``len(ds)`` is the number of (complete) episodes; ``ds.episodes`` their :class:`EpisodeInfo`,
    ordered by spec index (episodes without one follow, in write order); ``ds.episode(i)`` loads one
    as a dict. :meth:`windows` and :meth:`labels` return numpy arrays
    (``as_torch=True`` for a torch tensor sharing the memory). The file is opened only while
    reading (and without HDF5 file locking, so a dataset can be read while ``dmpc collect`` is still
    appending to it; episodes appear once complete).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DmpcError(f"{self.path}: no such dataset file")
        try:
            self._read_metadata()
        except (OSError, KeyError, RuntimeError, ValueError) as exc:  # damaged, or caught mid-write
            raise DmpcError(f"{self.path}: cannot read the dataset ({type(exc).__name__}: {exc})") from None
        self._rows: np.ndarray | None = None
        self._label_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def _read_metadata(self) -> None:
        with self._open() as f:
            _check_format(f, self.path)
            self.layout = Layout.from_json(str(f.attrs["layout"]))
            self.env_config: dict[str, Any] = json.loads(str(f.attrs.get("env_config", "{}")))
            self.meta: dict[str, Any] = json.loads(str(f.attrs.get("meta", "{}")))
            self.format_version = int(f.attrs["format_version"])
            self.action_bounds = (
                (f["action_low"][()], f["action_high"][()]) if "action_low" in f and "action_high" in f else None
            )
            infos = []
            groups = _complete_groups(f)
            # Collected episodes are ordered by spec index, so a run resumed after an interrupt (which
            # may have written a later spec before an earlier one) reads exactly like an uninterrupted one.
            groups.sort(key=lambda ig: (int(ig[1].attrs.get("spec_index", -1)) < 0,
                                        int(ig[1].attrs.get("spec_index", -1)), ig[0]))
            for pos, (index, g) in enumerate(groups):
                infos.append(
                    EpisodeInfo(
                        position=pos,
                        index=index,
                        name=g.name.rsplit("/", 1)[-1],
                        length=int(g.attrs["length"]),
                        spec_index=int(g.attrs.get("spec_index", -1)),
                        seed=int(g.attrs.get("seed", -1)),
                        terminated=bool(g.attrs.get("terminated", False)),
                        truncated=bool(g.attrs.get("truncated", False)),
                        params=json.loads(str(g.attrs.get("params", "{}"))),
                        spec=json.loads(str(g.attrs.get("spec", "{}"))),
                        labels=tuple(sorted(g["labels"].keys())) if "labels" in g else (),
                    )
                )
        self.episodes: list[EpisodeInfo] = infos

    def _open(self) -> h5py.File:
        try:
            return h5py.File(self.path, "r", locking=False)
        except OSError as exc:
            if "locking flag" not in str(exc):
                raise DmpcError(f"{self.path}: cannot open as an HDF5 dataset ({exc})") from None
        try:  # this process itself has the file open for writing: HDF5 shares that handle
            return h5py.File(self.path, "r")
        except OSError as exc:
            raise DmpcError(f"{self.path}: cannot open as an HDF5 dataset ({exc})") from None

    # -- sizes -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(len(self)):
            yield self.episode(i)

    @property
    def lengths(self) -> np.ndarray:
        return np.array([e.length for e in self.episodes], dtype=np.int64)

    @property
    def num_steps(self) -> int:
        return int(self.lengths.sum())

    @property
    def spec_indices(self) -> list[int]:
        return [e.spec_index for e in self.episodes]

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, episodes={len(self)}, steps={self.num_steps}, D={self.layout.dim})"

    # -- one episode -----------------------------------------------------------------------------
    def _info(self, i: int) -> EpisodeInfo:
        n = len(self.episodes)
        if not -n <= i < n:
            raise DmpcError(f"{self.path}: episode {i} out of range (the dataset has {n})")
        return self.episodes[i]

    def episode(self, i: int) -> dict[str, Any]:
        """Episode ``i`` (position in :attr:`episodes`): every array, ``labels`` as a dict, and attrs.

        Adds ``rows`` (T, D): the episode's [state, action] per step in Layout order.
        """
        info = self._info(i)
        with self._open() as f:
            g = f[EPISODES][info.name]
            out: dict[str, Any] = {k: g[k][()] for k in g if isinstance(g[k], h5py.Dataset)}
            out["labels"] = {k: v[()] for k, v in g["labels"].items()} if "labels" in g else {}
        out.update(
            index=info.index, length=info.length, spec_index=info.spec_index, seed=info.seed,
            terminated=info.terminated, truncated=info.truncated, params=info.params, spec=info.spec,
        )
        out["rows"] = self._compose(out["state"][: info.length], out["action"])
        return out

    def _compose(self, state: np.ndarray, action: np.ndarray) -> np.ndarray:
        rows = np.empty((state.shape[0], self.layout.dim), dtype=np.float32)
        rows[:, self.layout.indices("state")] = state
        rows[:, self.layout.indices("action")] = action
        return rows

    # -- windows ---------------------------------------------------------------------------------
    def rows(self) -> np.ndarray:
        """(sum T, D) float32: every step of every episode, episodes back to back (cached)."""
        if self._rows is None:
            parts = []
            with self._open() as f:
                for info in self.episodes:
                    g = f[EPISODES][info.name]
                    parts.append(self._compose(g["state"][: info.length], g["action"][()]))
            self._rows = np.concatenate(parts) if parts else np.zeros((0, self.layout.dim), np.float32)
        return self._rows

    def _check_length(self, length: int, stride: int) -> None:
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 1:
            raise DmpcError(f"window length L must be a positive integer, got {length!r}")
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise DmpcError(f"window stride must be a positive integer, got {stride!r}")

    @length_was_horizon
    def window_index(self, length: int, stride: int = 1) -> np.ndarray:
        """(N, 2) int64: (episode position, start step) of every window of ``length`` rows."""
        self._check_length(length, stride)
        parts = [
            np.stack([np.full(len(s), pos), s], axis=1)
            for pos, e in enumerate(self.episodes)
            if len(s := np.arange(0, e.length - length + 1, stride, dtype=np.int64))
        ]
        return np.concatenate(parts).astype(np.int64) if parts else np.zeros((0, 2), np.int64)

    @length_was_horizon
    def num_windows(self, length: int, stride: int = 1) -> int:
        return len(self.window_index(length, stride))

    def _starts(self, index: np.ndarray) -> np.ndarray:
        offsets = np.concatenate([[0], np.cumsum(self.lengths)])
        return offsets[index[:, 0]] + index[:, 1]

    @length_was_horizon
    def windows(
        self, length: int, stride: int = 1, *, index: np.ndarray | None = None, as_torch: bool = False
    ) -> Any:
        """(N, L, W) float32 trajectories: every window of L = ``length`` rows (or those in ``index``).

        ``index`` is an (N, 2) array of (episode position, start step), e.g. rows of
        :meth:`window_index`; use it (or :meth:`sample_windows`) to draw minibatches without
        materialising every window.
        """
        idx = self.window_index(length, stride) if index is None else np.asarray(index, dtype=np.int64)
        self._check_length(length, stride)
        self._check_index(idx, length)
        rows = self.rows()
        out = rows[self._starts(idx)[:, None] + np.arange(length)[None, :]]
        return _maybe_torch(out, as_torch)

    @length_was_horizon
    def sample_windows(
        self, n: int, length: int, rng: np.random.Generator | int | None = None, *, as_torch: bool = False
    ) -> Any:
        """(n, L, W): ``n`` windows of ``length`` rows drawn uniformly (with replacement) from all windows."""
        idx = self.window_index(length)
        if len(idx) == 0:
            raise DmpcError(f"{self.path}: no episode has {length} steps, so there are no windows of that length")
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        return self.windows(length, index=idx[rng.integers(0, len(idx), size=int(n))], as_torch=as_torch)

    def _check_index(self, idx: np.ndarray, length: int) -> None:
        if idx.ndim != 2 or idx.shape[1] != 2:
            raise DmpcError(f"window index must be (N, 2) (episode, start), got shape {idx.shape}")
        if len(idx) == 0:
            return
        if idx[:, 0].min() < 0 or idx[:, 0].max() >= len(self):
            raise DmpcError(f"window index: episode out of range 0..{len(self) - 1}")
        lengths = self.lengths[idx[:, 0]]
        if idx[:, 1].min() < 0 or np.any(idx[:, 1] + length > lengths):
            raise DmpcError(f"window index: a window of {length} steps runs past the end of its episode")

    def label_names(self) -> list[str]:
        """Labels present in every episode."""
        if not self.episodes:
            return []
        common = set(self.episodes[0].labels)
        for e in self.episodes[1:]:
            common &= set(e.labels)
        return sorted(common)

    def _label_all(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in self._label_cache:
            missing = [e.position for e in self.episodes if name not in e.labels]
            if missing:
                valid = ", ".join(self.label_names()) or "(none)"
                raise DmpcError(
                    f"{self.path}: label '{name}' is missing from episode {missing[0]}; common labels: {valid}"
                )
            parts, counts = [], []
            with self._open() as f:
                for info in self.episodes:
                    arr = f[EPISODES][info.name]["labels"][name][()]
                    parts.append(arr)
                    counts.append(len(arr))
            offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
            self._label_cache[name] = (np.concatenate(parts), offsets)
        return self._label_cache[name]

    @length_was_horizon
    def labels(
        self, name: str, length: int, stride: int = 1, *, offset: int = 0, index: np.ndarray | None = None,
        as_torch: bool = False,
    ) -> Any:
        """(N, L, ...) windows of L = ``length`` rows of the privileged label ``name``, aligned with :meth:`windows`.

        Row j of the window starting at step t is the label at time point ``t + j + offset``:
        ``offset=0`` pairs it with ``state[t + j]``; ``offset=1`` with the time point that action
        ``a[t + j]`` led to (use it for quantities produced by the action, e.g. joint torque, power).
        """
        if offset not in (0, 1):
            raise DmpcError(f"label offset must be 0 or 1, got {offset!r}")
        idx = self.window_index(length, stride) if index is None else np.asarray(index, dtype=np.int64)
        self._check_index(idx, length)
        data, offsets = self._label_all(name)
        counts = np.diff(offsets)
        if len(idx) and np.any(idx[:, 1] + length + offset > counts[idx[:, 0]]):
            raise DmpcError(f"{self.path}: label '{name}' has T rows, so offset={offset} runs past the episode end")
        starts = offsets[idx[:, 0]] + idx[:, 1] + offset
        return _maybe_torch(data[starts[:, None] + np.arange(length)[None, :]], as_torch)


def dataset_dt(ds: Any) -> float | None:
    """The control period a dataset records (``env_config.control_dt``, or ``dt``), or None."""
    for source in (getattr(ds, "env_config", {}) or {}, getattr(ds, "meta", {}) or {}):
        for key in ("control_dt", "dt"):
            value = source.get(key) if isinstance(source, dict) else None
            if isinstance(value, int | float) and not isinstance(value, bool) and value > 0:
                return float(value)
    return None


def _maybe_torch(arr: np.ndarray, as_torch: bool) -> Any:
    if not as_torch:
        return arr
    import torch

    return torch.from_numpy(np.ascontiguousarray(arr))


# ----------------------------------------------------------------------------------------------
# Minari export


def export_minari(
    dataset: Dataset | str | os.PathLike[str],
    dataset_id: str,
    *,
    datasets_path: str | os.PathLike[str] | None = None,
    author: str = "dmpc",
    description: str | None = None,
) -> Any:
    """Write ``dataset`` as the Minari dataset ``dataset_id``; returns the ``minari.MinariDataset``.

    ``datasets_path`` is the Minari root (default: ``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``);
    the dataset lands in ``<root>/<dataset_id>/data``. Minari's episodes get ``observations``
    (T+1 rows are required), ``actions``, ``rewards``, ``terminations``, ``truncations``, the
    episode seed, and ``infos`` holding ``state`` and every label with T+1 rows. The dmpc layout and
    env config go into the Minari description. Requires ``pip install minari`` (no JAX needed).
    """
    try:
        import gymnasium as gym
        import minari
        from minari.data_collector import EpisodeBuffer
    except ImportError as exc:
        raise DmpcError(f"export_minari: minari is not installed ({exc}); pip install 'dmpc[minari]'") from None
    ds = dataset if isinstance(dataset, Dataset) else Dataset(dataset)
    if len(ds) == 0:
        raise DmpcError(f"{ds.path}: no complete episodes to export")
    buffers = []
    obs_dim = act_dim = None
    for i in range(len(ds)):
        ep = ds.episode(i)
        t = ep["length"]
        obs = ep["observations"]
        if obs.shape[0] != t + 1:
            raise DmpcError(f"{ds.path}: episode {i} has {obs.shape[0]} observations; Minari needs T+1 = {t + 1}")
        infos = {k: v for k, v in ep["labels"].items() if len(v) == t + 1}
        if len(ep["state"]) == t + 1:
            infos["state"] = ep["state"]
        obs_dim, act_dim = obs.shape[1:], ep["actions"].shape[1:]
        buffers.append(
            EpisodeBuffer(
                id=i, seed=None if ep["seed"] < 0 else int(ep["seed"]), observations=obs, actions=ep["actions"],
                rewards=ep["rewards"], terminations=ep["terminations"], truncations=ep["truncations"],
                infos={k: np.asarray(v) for k, v in infos.items()},
            )
        )
    obs_space = gym.spaces.Box(-np.inf, np.inf, obs_dim, np.float32)
    if ds.action_bounds is not None:
        low, high = (np.asarray(b, dtype=np.float32) for b in ds.action_bounds)
        act_space = gym.spaces.Box(low, high, act_dim, np.float32)
    else:
        act_space = gym.spaces.Box(-np.inf, np.inf, act_dim, np.float32)
    text = description or f"Exported from dmpc dataset {ds.path.name}"
    text += f"\n\ndmpc layout: {ds.layout.to_json()}\n\nenv_config: {_dumps(ds.env_config)}"
    old = os.environ.get("MINARI_DATASETS_PATH")
    if datasets_path is not None:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(datasets_path).resolve())
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return minari.create_dataset_from_buffers(
                dataset_id, buffers, observation_space=obs_space, action_space=act_space, author=author,
                author_email="dmpc@localhost", code_permalink="https://github.com/dmpc/dmpc",
                algorithm_name=str(ds.meta.get("policy", "dmpc-collect")), description=text,
            )
    except ValueError as exc:
        raise DmpcError(f"export_minari: {exc}") from None
    finally:
        if datasets_path is not None:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old


__all__ = [
    "Dataset",
    "DatasetWriter",
    "Episode",
    "EpisodeInfo",
    "export_minari",
    "first_difference",
    "to_jsonable",
]
