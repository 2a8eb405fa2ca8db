"""Offscreen RGB frames of the Go2 (or any MuJoCo model) with a camera that follows the trunk.

Backends
--------
Rendering runs headless through EGL or OSMesa, both on the CPU when no GPU is present (about
13 frames/s at 320x240 measured on 2 cores). Debian/Ubuntu packages:

* ``apt-get install -y libosmesa6`` -- OSMesa; it also pulls ``libegl1``/``libegl-mesa0``,
  ``libgl1-mesa-dri`` and ``libgbm1``, so EGL works too;
* or ``libegl1 libgl1-mesa-dri`` for EGL alone.

Choose with ``MUJOCO_GL=egl`` or ``MUJOCO_GL=osmesa``. When ``MUJOCO_GL`` is unset, importing this
module sets it to ``egl`` (only if unset, and it only takes effect if MuJoCo is imported afterwards).
If MuJoCo was already imported with ``MUJOCO_GL`` unset (it then defaults to GLFW, which needs a
display) and there is no ``DISPLAY``, the first renderer switches MuJoCo's offscreen context class to
EGL, or OSMesa when EGL fails. :func:`gl_backend` tells which one is in use;
:func:`check_backend` raises :class:`~dmpc.errors.DmpcError` naming the packages when none works.

Use
---
``FrameGrabber(model)`` renders ``grab(data)`` frames; :func:`grab_frame` is the one-shot form;
:func:`render_episode` rolls a policy in an env and writes the video (MP4, or GIF by extension,
see :mod:`dmpc.io.video`)::

    env = Go2Env(); demo = Demonstrator(env.config); demo.reset(0)
    render_episode(env, demo.act, seconds=5, path="go2.mp4", reset_options={"command": [0.5, 0, 0]})
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_MUJOCO_GL_WAS_SET = bool(os.environ.get("MUJOCO_GL"))
_MUJOCO_PREIMPORTED = "mujoco" in sys.modules
if not _MUJOCO_GL_WAS_SET:
    os.environ["MUJOCO_GL"] = "egl"

import mujoco  # noqa: E402  (MUJOCO_GL must be set first)
import numpy as np  # noqa: E402

from dmpc.closeable import Closeable  # noqa: E402
from dmpc.errors import DmpcError  # noqa: E402

PACKAGES_HINT = "apt-get install -y libosmesa6 (brings EGL too), or libegl1 libgl1-mesa-dri; then MUJOCO_GL=egl"
_backend: str | None = None
_backend_error: str | None = None
_backend_ok = False


def _gl_module() -> Any:
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # older MuJoCo layout
        from mujoco import gl_context  # type: ignore[no-redef]
    return gl_context


def _switch_headless() -> str | None:
    """MuJoCo was imported before us without MUJOCO_GL and there is no display: use EGL, else OSMesa."""
    gl = _gl_module()
    errors = []
    for name in ("egl", "osmesa"):
        try:
            module = __import__(f"mujoco.{name}", fromlist=["GLContext"])
            ctx = module.GLContext(16, 16)
            ctx.free()
            gl.GLContext = module.GLContext
            return name
        except Exception as exc:  # missing library, wrong PYOPENGL_PLATFORM, no device
            errors.append(f"{name}: {exc}")
    raise DmpcError(f"no offscreen OpenGL backend ({'; '.join(errors)}); {PACKAGES_HINT}")


def gl_backend() -> str:
    """The offscreen backend renderers use: 'egl', 'osmesa', 'glfw', ... (decided once per process)."""
    global _backend
    if _backend is None:
        env = os.environ.get("MUJOCO_GL", "").lower()
        if _MUJOCO_PREIMPORTED and not _MUJOCO_GL_WAS_SET and not os.environ.get("DISPLAY"):
            cls = getattr(_gl_module(), "GLContext", None)
            current = getattr(cls, "__module__", "") or ""
            _backend = _switch_headless() if "glfw" in current or cls is None else current.split(".")[-1]
        else:
            _backend = env or "glfw"
    return _backend


def check_backend() -> str:
    """Create (and free) a tiny renderer; returns the backend name or raises DmpcError naming the packages."""
    global _backend_error, _backend_ok
    if _backend_error is not None:
        raise DmpcError(_backend_error)
    try:
        name = gl_backend()
        if not _backend_ok:
            model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
            renderer = mujoco.Renderer(model, 8, 8)
            renderer.close()
            _backend_ok = True
        return name
    except DmpcError as exc:
        _backend_error = str(exc)
        raise
    except Exception as exc:
        _backend_error = f"offscreen rendering with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} failed ({exc}); " \
                         f"{PACKAGES_HINT}"
        raise DmpcError(_backend_error) from None


@dataclass
class TrackingCamera:
    """A free camera that looks at a body from a fixed distance and angles (world frame, no roll).

    ``azimuth`` 90 looks from the robot's left side when it faces +x; ``elevation`` is negative to look
    down. ``height`` fixes the look-at height above the ground (None: follow the body's height too).
    ``heading=True`` turns the camera with the body's yaw (a chase camera).
    """

    body: str = "trunk"
    distance: float = 1.6
    azimuth: float = 120.0
    elevation: float = -20.0
    height: float | None = 0.25
    heading: bool = False


@dataclass(frozen=True)
class RenderQuality:
    """What a frame costs on a CPU renderer: shadow map size, reflections, multisampling."""

    shadow_size: int
    reflection: bool
    samples: int


# Measured at 320x240 on the shared 2-core CPU (EGL on llvmpipe), per frame: the model's own
# settings (shadow map 4096, reflections, 4x MSAA) 266 ms; shadows 1024, no reflection, no MSAA
# 47 ms; no shadows either 16 ms. The frame size barely matters; the shadow map does.
QUALITIES = {
    "fast": RenderQuality(shadow_size=1024, reflection=False, samples=0),
    "high": RenderQuality(shadow_size=4096, reflection=True, samples=4),
}


class FrameGrabber(Closeable):
    """Renders (H, W, 3) uint8 frames of ``model`` for any ``data``, camera tracking a body.

    ``camera`` is a :class:`TrackingCamera` (default: follow ``trunk``, or the world origin when the
    model has no such body) or the name of a camera defined in the model. ``quality`` is a key of
    :data:`QUALITIES` ("fast": small shadow map, no reflection or MSAA, ~6x cheaper on a CPU), or
    None for the model's own visual settings.
    """

    def __init__(self, model: mujoco.MjModel, width: int = 640, height: int = 480, *,
                 camera: TrackingCamera | str | None = None, quality: str | None = None) -> None:
        if width < 1 or height < 1:
            raise DmpcError(f"render size: width and height must be positive, got {width}x{height}")
        if quality is not None and quality not in QUALITIES:
            raise DmpcError(f"render quality: '{quality}' is not one of {sorted(QUALITIES)}")
        check_backend()
        self.model = model
        vis = model.vis.global_
        vis.offwidth, vis.offheight = max(int(vis.offwidth), width), max(int(vis.offheight), height)
        self.width, self.height = int(width), int(height)
        preset = QUALITIES[quality] if quality is not None else None
        kept = (int(model.vis.quality.shadowsize), int(model.vis.quality.offsamples))
        if preset is not None:  # read when the GL context is made, then restored
            model.vis.quality.shadowsize, model.vis.quality.offsamples = preset.shadow_size, preset.samples
        try:
            self._renderer = mujoco.Renderer(model, self.height, self.width)
        finally:
            model.vis.quality.shadowsize, model.vis.quality.offsamples = kept
        if preset is not None and not preset.reflection:
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._named: int | None = None
        self.camera = camera if camera is not None else TrackingCamera()
        if isinstance(self.camera, str):
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera)
            if cam_id < 0:
                names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
                raise DmpcError(f"render camera '{self.camera}': not in the model; cameras: {names or '(none)'}")
            self._named = cam_id
        else:
            self._body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.camera.body)
            self._cam = mujoco.MjvCamera()
            self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            self._cam.distance = self.camera.distance
            self._cam.elevation = self.camera.elevation

    def _update_camera(self, data: mujoco.MjData) -> mujoco.MjvCamera:
        cam, spec = self._cam, self.camera
        assert isinstance(spec, TrackingCamera)
        pos = data.xpos[self._body] if self._body >= 0 else np.zeros(3)
        cam.lookat[:] = pos
        if spec.height is not None:
            cam.lookat[2] = spec.height
        az = spec.azimuth
        if spec.heading and self._body >= 0:
            rot = data.xmat[self._body].reshape(3, 3)
            az += float(np.degrees(np.arctan2(rot[1, 0], rot[0, 0])))
        cam.azimuth = az
        return cam

    def grab(self, data: mujoco.MjData) -> np.ndarray:
        """The frame of the current ``data`` (call ``mj_forward``/``mj_kinematics`` first if you set qpos)."""
        camera: Any = self._named if self._named is not None else self._update_camera(data)
        self._renderer.update_scene(data, camera=camera)
        return self._renderer.render().copy()

    __call__ = grab

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None  # type: ignore[assignment]


_grabbers: dict[tuple[int, int, int], FrameGrabber] = {}


def grab_frame(model: mujoco.MjModel, data: mujoco.MjData, width: int = 640, height: int = 480) -> np.ndarray:
    """One frame of (model, data) with the default trunk-tracking camera (renderer cached per model and size)."""
    key = (id(model), width, height)
    grabber = _grabbers.get(key)
    if grabber is None or grabber.model is not model:
        if len(_grabbers) >= 4:
            _grabbers.pop(next(iter(_grabbers))).close()
        grabber = _grabbers[key] = FrameGrabber(model, width, height)
    return grabber.grab(data)


def _physics(env: Any) -> tuple[mujoco.MjModel, mujoco.MjData]:
    base = getattr(env, "unwrapped", env)
    model, data = getattr(base, "model", None), getattr(base, "data", None)
    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        raise DmpcError(f"render: {type(base).__name__} has no MuJoCo 'model' and 'data' attributes to render")
    return model, data


def _control_dt(env: Any) -> float:
    base = getattr(env, "unwrapped", env)
    cfg = getattr(base, "config", None)
    for value in (getattr(cfg, "control_dt", None), getattr(base, "dt", None)):
        if value:
            return float(value)
    fps = getattr(base, "metadata", {}).get("render_fps")
    if fps:
        return 1.0 / float(fps)
    model, _ = _physics(env)
    return float(model.opt.timestep)


@dataclass
class RenderResult:
    path: Path
    frames: int
    steps: int
    terminated: bool


def render_episode(
    env: Any,
    policy: Callable[[Any, dict[str, Any]], Any],
    seconds: float,
    path: str | os.PathLike[str],
    fps: float = 50.0,
    width: int = 640,
    height: int = 480,
    *,
    seed: int | None = None,
    reset_options: Mapping[str, Any] | None = None,
    camera: TrackingCamera | str | None = None,
    reset: bool = True,
    quality: str | None = None,
) -> RenderResult:
    """Roll ``policy(obs, info) -> action`` in ``env`` for ``seconds`` and write a video to ``path``.

    Frames are taken every ``1/fps`` s of simulated time (at control steps; with fps above the
    control rate every step is one frame). Stops early when the episode terminates or truncates.
    ``reset=False`` continues from the env's current state (then ``policy`` first sees ``obs=None``
    and ``info={}`` unless you roll it yourself).
    """
    from dmpc.io.video import VideoWriter

    if not (np.isfinite(seconds) and seconds > 0):
        raise DmpcError(f"render seconds: must be positive, got {seconds}")
    if not (np.isfinite(fps) and fps > 0):
        raise DmpcError(f"render fps: must be positive, got {fps}")
    model, data = _physics(env)
    dt = _control_dt(env)
    steps = max(1, int(round(seconds / dt)))
    frame_every = 1.0 / float(fps)
    k = 1  # index of the next frame
    obs, info = env.reset(seed=seed, options=dict(reset_options) if reset_options else None) if reset else (None, {})
    model, data = _physics(env)  # reset may rebuild them
    terminated = False
    n = 0
    with FrameGrabber(model, width, height, camera=camera, quality=quality) as grab, \
            VideoWriter(path, fps=fps) as video:
        video.append(grab(data))
        t = 0.0
        for n in range(1, steps + 1):  # noqa: B007
            obs, _, term, trunc, info = env.step(policy(obs, info))
            t += dt
            if t + 1e-9 >= k * frame_every:
                video.append(grab(data))
                k = int((t + 1e-9) / frame_every) + 1
            if term or trunc:
                terminated = bool(term)
                break
    return RenderResult(path=video.path, frames=video.frames, steps=n, terminated=terminated)


__all__ = [
    "FrameGrabber",
    "RenderResult",
    "TrackingCamera",
    "check_backend",
    "gl_backend",
    "grab_frame",
    "render_episode",
]
