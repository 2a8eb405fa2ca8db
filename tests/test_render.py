"""Offscreen frames with a trunk-tracking camera, episode videos (MP4 and GIF), the video writer."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import imageio.v3 as iio
import mujoco
import numpy as np
import pytest
from puck import puck_xml

from dmpc.errors import DmpcError
from dmpc.io.video import VideoWriter, write_video
from dmpc.robots.go2 import render

XML = puck_xml(damping=0.2, gear=5.0, offscreen=(160, 120))  # the red cube


def _backend_or_skip() -> str:
    try:
        return render.check_backend()
    except DmpcError as exc:
        pytest.skip(f"no offscreen OpenGL backend can be created here: {exc}")


class SlideEnv(gymnasium.Env):
    """A red cube that slides along x when pushed; 50 Hz control."""

    metadata = {"render_fps": 50}

    def __init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_string(XML)
        self.data = mujoco.MjData(self.model)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (4,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        return np.zeros(4, np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.data.ctrl[:] = action
        mujoco.mj_step(self.model, self.data, nstep=2)
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float32), 0.0, False, False, {}


def red_fraction(img: np.ndarray) -> float:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return float(((r > 80) & (r > 3 * g) & (r > 3 * b)).mean())


def test_tracking_camera_keeps_the_trunk_in_view() -> None:
    _backend_or_skip()
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    cam = render.TrackingCamera(distance=1.0, azimuth=90.0, elevation=-30.0, height=0.15)
    with render.FrameGrabber(model, 160, 120, camera=cam) as grab:
        mujoco.mj_forward(model, data)
        near = grab(data)
        assert near.shape == (120, 160, 3) and near.dtype == np.uint8
        data.qpos[:] = (8.0, -5.0)  # far away: a fixed camera would lose it
        mujoco.mj_forward(model, data)
        far = grab(data)
    assert red_fraction(near) > 0.03 and red_fraction(far) > 0.03
    assert abs(red_fraction(near) - red_fraction(far)) < 0.02  # same view of the cube
    centre = far[50:70, 70:90]
    assert red_fraction(centre) > 0.5
    one = render.grab_frame(model, data, 160, 120)  # one-shot form, default camera
    assert one.shape == (120, 160, 3) and red_fraction(one) > 0.01
    assert render.gl_backend() in ("egl", "osmesa", "glfw", "glx")


def test_frame_grabber_grows_the_offscreen_buffer_and_names_cameras() -> None:
    _backend_or_skip()
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with render.FrameGrabber(model, 200, 150) as grab:  # larger than offwidth/offheight in the XML
        assert grab(data).shape == (150, 200, 3)
    with pytest.raises(DmpcError, match="render camera 'top': not in the model"):
        render.FrameGrabber(model, 32, 24, camera="top")


def test_fast_quality_renders_the_scene_and_leaves_the_model_as_it_was() -> None:
    _backend_or_skip()
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    kept = (int(model.vis.quality.shadowsize), int(model.vis.quality.offsamples))
    with render.FrameGrabber(model, 96, 72) as full, render.FrameGrabber(model, 96, 72, quality="fast") as fast:
        a, b = full(data), fast(data)
    assert (int(model.vis.quality.shadowsize), int(model.vis.quality.offsamples)) == kept
    assert red_fraction(b) > 0.02 and abs(red_fraction(a) - red_fraction(b)) < 0.02  # the same cube, in view
    with pytest.raises(DmpcError, match=r"render quality: 'ultra' is not one of \['fast', 'high'\]"):
        render.FrameGrabber(model, 32, 24, quality="ultra")


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_render_episode_writes_a_video(tmp_path: Path, suffix: str) -> None:
    _backend_or_skip()
    env = SlideEnv()
    path = tmp_path / f"slide{suffix}"
    result = render.render_episode(env, lambda obs, info: np.array([1.0, 0.0]), seconds=0.5, path=path, fps=10,
                                   width=96, height=72)
    assert result.path == path and path.stat().st_size > 0
    assert result.steps == 25 and result.frames == 1 + 5  # the reset frame, then one every 0.1 s
    frames = iio.imread(path, index=None)
    assert frames.shape[0] == result.frames and frames.shape[1:3] == (72, 96)
    assert env.data.qpos[0] > 0.1  # it moved, and the camera followed
    assert red_fraction(frames[-1]) > 0.02


def test_go2_render(tmp_path: Path) -> None:
    _backend_or_skip()
    from dmpc.robots.go2.demonstrator import Demonstrator
    from dmpc.robots.go2.env import Go2Env

    env = Go2Env()
    demo = Demonstrator(env.config)
    demo.reset(0)
    result = render.render_episode(env, demo.act, seconds=0.2, path=tmp_path / "go2.mp4", fps=25, width=128,
                                   height=96, seed=0, reset_options={"command": [0.5, 0.0, 0.0]})
    assert result.frames == 6 and result.steps == 10 and not result.terminated
    frames = iio.imread(result.path, index=None)
    assert frames.shape == (6, 96, 128, 3) and frames.std() > 10  # a scene, not a blank image


def test_video_writer_refusals() -> None:
    with pytest.raises(DmpcError, match="unknown video extension '.avi'"):
        VideoWriter("x.avi")
    with pytest.raises(DmpcError, match="fps"):
        VideoWriter("x.mp4", fps=0)


def test_video_formats(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    frames = [np.full((31, 41, 3), i * 40, np.uint8) for i in range(5)]
    mp4 = write_video(tmp_path / "a.mp4", frames, fps=10)  # odd size: padded for H.264
    assert iio.imread(mp4, index=None).shape[:3] == (5, 32, 42)
    gif = write_video(tmp_path / "a.gif", [f.astype(np.float32) / 255.0 for f in frames], fps=10)
    assert iio.imread(gif, index=None).shape[:3] == (5, 31, 41)
    with VideoWriter(tmp_path / "b.mp4") as video, pytest.raises(DmpcError, match="size 10x10 differs"):
        video.append(frames[0])
        video.append(np.zeros((10, 10, 3), np.uint8))
    import dmpc.io.video

    monkeypatch.setattr(dmpc.io.video, "ffmpeg_available", lambda: False)
    with pytest.warns(RuntimeWarning, match="no ffmpeg"):
        out = write_video(tmp_path / "c.mp4", frames, fps=10)
    assert out == tmp_path / "c.gif" and out.exists() and not (tmp_path / "c.mp4").exists()
