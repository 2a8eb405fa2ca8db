"""The episode dataset file: round trip, windows, labels, crash leftovers, refusals, Minari export."""

from __future__ import annotations

import inspect
import json
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from dmpc.errors import DmpcError
from dmpc.io.dataset import Dataset, DatasetWriter, Episode, export_minari, first_difference
from dmpc.layout import Field, Layout

LAYOUT = Layout((Field("pos", 2), Field("vel", 2), Field("force", 2, "action", ("x", "y"))))
OTHER = Layout((Field("pos", 3), Field("force", 2, "action")))
CONFIG = {"dt": 0.02, "drag": 0.1, "nested": {"gain": [1.0, 2.0]}}


def make_episode(t: int, seed: int, spec_index: int | None = None) -> Episode:
    """An episode whose values encode (seed, time) so windows and labels can be checked exactly."""
    rng = np.random.default_rng(seed)
    time_idx = np.arange(t + 1, dtype=np.float64)
    state = np.stack([seed + time_idx, time_idx, rng.normal(size=t + 1), rng.normal(size=t + 1)], axis=1)
    action = np.stack([-(seed + time_idx[:t]), rng.normal(size=t)], axis=1)
    return Episode(
        observations=state.astype(np.float32),
        actions=action,
        rewards=rng.normal(size=t),
        terminations=np.zeros(t, dtype=bool),
        truncations=np.r_[np.zeros(t - 1, dtype=bool), True],
        state=state,
        action=action,
        labels={"time": time_idx, "feet": rng.normal(size=(t + 1, 4, 3)), "contact": rng.random((t + 1, 4)) > 0.5},
        commands=np.tile([0.5, 0.0, 0.1], (t, 1)),
        params={"mass": 1.5 + seed, "com": np.array([0.1, 0.0, -0.02])},
        spec={"index": spec_index, "command": [0.5, 0.0, 0.1]},
        spec_index=spec_index,
        seed=seed,
    )


def write(path: Path, lengths: list[int], layout: Layout = LAYOUT) -> list[Episode]:
    eps = [make_episode(t, seed=10 * i, spec_index=i) for i, t in enumerate(lengths)]
    with DatasetWriter(path, layout, CONFIG, meta={"who": "test"}, action_bounds=([-1, -1], [1, 1])) as w:
        for ep in eps:
            w.add_episode(ep)
    return eps


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "d.h5"
    eps = write(path, [10, 7, 12])
    ds = Dataset(path)
    assert len(ds) == 3 and ds.num_steps == 29
    assert ds.layout == LAYOUT and ds.env_config == CONFIG and ds.meta == {"who": "test"}
    assert ds.spec_indices == [0, 1, 2]
    np.testing.assert_array_equal(ds.action_bounds[1], [1, 1])
    for i, ep in enumerate(eps):
        got = ds.episode(i)
        np.testing.assert_allclose(got["state"], ep.state, rtol=1e-6)
        np.testing.assert_allclose(got["action"], ep.action, rtol=1e-6)
        np.testing.assert_allclose(got["rewards"], ep.rewards)
        np.testing.assert_array_equal(got["truncations"], ep.truncations)
        np.testing.assert_array_equal(got["labels"]["contact"], ep.labels["contact"])
        assert got["labels"]["feet"].shape == (ep.length + 1, 4, 3)
        assert got["commands"].shape == (ep.length, 3)
        assert got["observations"].shape == (ep.length + 1, 4)
        assert got["rows"].shape == (ep.length, LAYOUT.dim)
        assert got["params"]["com"] == pytest.approx([0.1, 0.0, -0.02]) and got["seed"] == 10 * i
        assert got["truncated"] and not got["terminated"]
    assert ds.label_names() == ["contact", "feet", "time"]


def test_windows(tmp_path: Path) -> None:
    path = tmp_path / "d.h5"
    write(path, [10, 7, 12])
    ds = Dataset(path)
    x = ds.windows(5)
    assert x.shape == (6 + 3 + 8, 5, LAYOUT.dim) and x.dtype == np.float32
    # window 7 = episode 1 (seed 10), start 1: state pos x = seed + t, action x = -(seed + t)
    np.testing.assert_allclose(x[7, :, LAYOUT.index("pos", [0])[0]], 10 + np.arange(1, 6))
    np.testing.assert_allclose(x[7, :, LAYOUT.index("force", ["x"])[0]], -(10 + np.arange(1, 6)))
    np.testing.assert_allclose(x[7], ds.episode(1)["rows"][1:6])
    assert ds.windows(5, stride=3).shape == (2 + 1 + 3, 5, LAYOUT.dim)
    assert ds.windows(11).shape == (2, 11, LAYOUT.dim)  # only the 12-step episode fits
    assert ds.windows(13).shape == (0, 13, LAYOUT.dim)
    idx = ds.window_index(4)
    np.testing.assert_allclose(ds.windows(4, index=idx[[0, -1]]), ds.windows(4)[[0, -1]])
    batch = ds.sample_windows(16, 4, rng=0, as_torch=True)
    assert tuple(batch.shape) == (16, 4, LAYOUT.dim)
    for bad in (0, -1, 2.5):
        with pytest.raises(DmpcError, match="window length"):
            ds.windows(bad)  # type: ignore[arg-type]
    with pytest.raises(DmpcError, match="past the end"):
        ds.windows(5, index=np.array([[1, 5]]))
    with pytest.raises(DmpcError, match="no episode has 20 steps"):
        ds.sample_windows(2, 20)


def test_window_length_keyword_and_its_deprecated_name(tmp_path: Path) -> None:
    """The window size is ``length=`` (its rows, L = H + 1); ``horizon=`` still works for one release, with a
    DeprecationWarning naming ``length=``, and passing both is a TypeError."""
    path = tmp_path / "d.h5"
    write(path, [10, 7, 12])
    ds = Dataset(path)
    for method in (ds.window_index, ds.num_windows, ds.windows, ds.sample_windows, ds.labels):
        params = list(inspect.signature(method).parameters)
        assert "length" in params and "horizon" not in params, method.__name__
    calls = {
        "window_index": lambda **kw: ds.window_index(stride=2, **kw),
        "num_windows": lambda **kw: ds.num_windows(**kw),
        "windows": lambda **kw: ds.windows(**kw),
        "sample_windows": lambda **kw: ds.sample_windows(3, rng=0, **kw),
        "labels": lambda **kw: ds.labels("time", offset=1, **kw),
    }
    for name, call in calls.items():
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the new name warns about nothing
            new = call(length=4)
        with pytest.warns(DeprecationWarning, match=rf"Dataset\.{name}\(\): the keyword horizon= is deprecated.*"
                                                    r"use length= \(the rows of each window: L = H \+ 1") as rec:
            old = call(horizon=4)
        assert rec[0].filename == __file__  # points at the caller
        np.testing.assert_array_equal(old, new)
        with pytest.raises(TypeError, match=rf"Dataset\.{name}\(\) got both length= and its deprecated name horizon="):
            call(length=4, horizon=4)
    assert ds.num_windows(length=4) == 7 + 4 + 9
    with pytest.raises(TypeError, match="got both length="):
        ds.windows(4, horizon=4)  # length by position, horizon by keyword
    with pytest.raises(TypeError, match="length"):
        ds.windows()  # type: ignore[call-arg]


def test_windows_follow_layout_order(tmp_path: Path) -> None:
    """An action field declared between state fields lands in its declared columns."""
    mixed = Layout((Field("pos", 2), Field("force", 2, "action"), Field("vel", 2)))
    path = tmp_path / "d.h5"
    write(path, [6], layout=mixed)
    ds = Dataset(path)
    ep = ds.episode(0)
    x = ds.windows(6)[0]
    np.testing.assert_allclose(x[:, mixed.slice("force")], ep["action"])
    np.testing.assert_allclose(x[:, mixed.slice("vel")], ep["state"][:6, 2:4])


def test_labels_aligned_with_windows(tmp_path: Path) -> None:
    path = tmp_path / "d.h5"
    write(path, [10, 7])
    ds = Dataset(path)
    lab = ds.labels("time", 4)
    assert lab.shape == (7 + 4, 4)
    win = ds.windows(4)
    np.testing.assert_allclose(lab, win[:, :, LAYOUT.index("pos", [1])[0]])  # pos y encodes the time index
    np.testing.assert_allclose(ds.labels("time", 4, offset=1), lab + 1)
    assert ds.labels("feet", 4).shape == (11, 4, 4, 3)
    assert ds.labels("contact", 3, stride=2).dtype == bool
    with pytest.raises(DmpcError, match="label 'nope'"):
        ds.labels("nope", 4)


def test_incomplete_episode_is_ignored_and_dropped_on_resume(tmp_path: Path) -> None:
    path = tmp_path / "d.h5"
    write(path, [8, 9])
    with h5py.File(path, "a") as f:  # what a writer killed mid-episode leaves behind
        g = f["episodes"].create_group("ep_000002")
        g.create_dataset("state", data=np.zeros((5, 4)))
        g.attrs["index"] = 2
    ds = Dataset(path)
    assert len(ds) == 2 and ds.num_windows(8) == 1 + 2
    with DatasetWriter(path, LAYOUT, CONFIG, mode="resume") as w:
        assert w.dropped == 1 and len(w) == 2 and w.spec_indices == {0, 1}
        assert w.add_episode(make_episode(5, seed=99, spec_index=2)) == 2
    ds = Dataset(path)
    assert len(ds) == 3 and ds.episode(2)["seed"] == 99 and ds.episode(2)["length"] == 5


def test_read_while_a_writer_holds_the_file(tmp_path: Path) -> None:
    path = tmp_path / "d.h5"
    with DatasetWriter(path, LAYOUT, CONFIG) as w:
        w.add_episode(make_episode(6, seed=1, spec_index=0))
        assert len(Dataset(path)) == 1
        w.add_episode(make_episode(6, seed=2, spec_index=1))
        assert len(Dataset(path)) == 2


def test_refusals(tmp_path: Path) -> None:
    path = tmp_path / "d.h5"
    write(path, [5])
    with pytest.raises(DmpcError, match=r"d\.h5.*another layout"):
        DatasetWriter(path, OTHER, CONFIG, mode="resume")
    with pytest.raises(DmpcError, match=r"d\.h5: already exists"):
        DatasetWriter(path, LAYOUT, CONFIG, mode="create")
    with pytest.raises(DmpcError, match=r"env_config\.nested\.gain\[1\] differs"):
        DatasetWriter(path, LAYOUT, {**CONFIG, "nested": {"gain": [1.0, 3.0]}}, mode="resume")
    assert len(Dataset(path)) == 1  # refused writers left the file as it was
    with pytest.raises(DmpcError, match="missing.h5: no such dataset file"):
        Dataset(tmp_path / "missing.h5")
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(DmpcError, match="text.h5: cannot open"):
        Dataset(tmp_path / "text.h5")
    with h5py.File(tmp_path / "plain.h5", "w") as f:
        f.create_dataset("x", data=[1])
    with pytest.raises(DmpcError, match="plain.h5: not a dmpc episode dataset"):
        Dataset(tmp_path / "plain.h5")
    with pytest.raises(DmpcError, match="plain.h5: not a dmpc episode dataset"):
        DatasetWriter(tmp_path / "plain.h5", LAYOUT, mode="resume")
    with pytest.raises(DmpcError, match="mode"):
        DatasetWriter(tmp_path / "new.h5", LAYOUT, mode="append")  # type: ignore[arg-type]


def test_bad_episode_shapes(tmp_path: Path) -> None:
    with DatasetWriter(tmp_path / "d.h5", LAYOUT) as w:
        ep = make_episode(5, seed=0)
        ep.state = ep.state[:, :3]
        with pytest.raises(DmpcError, match="'state'"):
            w.add_episode(ep)
        ep = make_episode(5, seed=0)
        ep.rewards = ep.rewards[:4]
        with pytest.raises(DmpcError, match="'rewards'"):
            w.add_episode(ep)
        ep = make_episode(5, seed=0)
        ep.action[2, 0] = np.nan
        with pytest.raises(DmpcError, match="'action': contains NaN"):
            w.add_episode(ep)
        ep = make_episode(5, seed=0)
        ep.labels["feet"] = ep.labels["feet"][:3]
        with pytest.raises(DmpcError, match="labels.feet"):
            w.add_episode(ep)
        w.add_episode(make_episode(5, seed=0))  # a refused episode leaves nothing behind
    assert len(Dataset(tmp_path / "d.h5")) == 1


def test_first_difference() -> None:
    assert first_difference({"a": 1, "b": [1, 2]}, {"a": 1, "b": [1, 2]}) is None
    assert first_difference({"a": 1, "b": [1, 2]}, {"a": 1, "b": [1, 3]}) == "b[1]"
    assert first_difference({"a": {"x": 1}}, {"a": {"y": 1}}) == "a.x"


def test_minari_export_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    minari = pytest.importorskip("minari")
    path = tmp_path / "d.h5"
    eps = write(path, [10, 7])
    root = tmp_path / "minari"
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    exported = export_minari(path, "dmpc/test-v0", datasets_path=root)
    assert exported.total_episodes == 2 and exported.total_steps == 17
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    loaded = minari.load_dataset("dmpc/test-v0")
    got = list(loaded.iterate_episodes())
    assert len(got) == 2
    for ep, m in zip(eps, got, strict=True):
        np.testing.assert_allclose(m.observations, ep.observations)
        np.testing.assert_allclose(m.actions, ep.actions, rtol=1e-6)
        np.testing.assert_allclose(m.rewards, ep.rewards)
        np.testing.assert_array_equal(m.truncations, ep.truncations)
        np.testing.assert_allclose(m.infos["state"], ep.state, rtol=1e-6)
        np.testing.assert_array_equal(m.infos["contact"], ep.labels["contact"])
    description = loaded.storage.metadata["description"]
    assert json.loads(description.split("dmpc layout: ")[1].split("\n")[0]) == LAYOUT.to_dict()
    assert loaded.action_space.shape == (2,) and float(loaded.action_space.high[0]) == 1.0
    with pytest.raises(DmpcError, match="already exists"):
        export_minari(path, "dmpc/test-v0", datasets_path=root)
