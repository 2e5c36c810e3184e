"""Offscreen pictures of a MuJoCo task: a task that films itself, and the film as a GIF.

MuJoCo draws without a display through EGL or OSMesa (``MUJOCO_GL``); on Debian they
come with ``libegl1 libegl-mesa0 libgl1-mesa-dri`` or ``libosmesa6``. Which one works is
found by drawing one picture in a child process, because a process that has loaded
PyOpenGL for one platform cannot switch to another: ``offscreen_backend`` picks it once
per process and sets ``MUJOCO_GL`` (a value the user set is taken as it is). The viewer
(gymnasium's ``OffScreenViewer``) reads ``MUJOCO_GL`` when it is made, so the choice may
come after MuJoCo is imported, as it is by the task registry. Any task
whose environment holds a ``mujoco.MjModel`` and ``MjData`` (the Fetch tasks,
CartPoleGoal) can be filmed; the camera is the environment's own default where it names
one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from controllers.protocols import StepResult
from controllers.tasks import GymTask

BACKENDS = ("egl", "osmesa")
"""Tried in this order when ``MUJOCO_GL`` is not set."""
DEBIAN_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa)"
GUIDE_COLOUR = (230, 126, 34)
"""The border of a frame after a step the guide took (the supervisor's takeover)."""

_PROBE = """
import json, sys
try:
    import mujoco
    from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer
    scene = '<mujoco><worldbody><geom size="1"/></worldbody></mujoco>'
    model = mujoco.MjModel.from_xml_string(scene)
    viewer = OffScreenViewer(model, mujoco.MjData(model), 8, 8)
    picture = viewer.render(render_mode="rgb_array")
    viewer.close()
    print(json.dumps({"ok": picture.shape == (8, 8, 3)}))
except Exception as exc:
    print(json.dumps({"ok": False, "reason": f"{type(exc).__name__}: {exc}".splitlines()[0]}))
"""


class RenderUnavailable(RuntimeError):
    """No offscreen OpenGL works here, or the task is not simulated by MuJoCo."""


def probe_backend(backend: str, timeout_s: float = 60.0) -> str | None:
    """None when ``backend`` draws a picture in a fresh process, else why it did not."""
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired:
        return f"no picture within {timeout_s:.0f} s"
    lines = done.stdout.decode(errors="replace").strip().splitlines()
    try:
        answer = json.loads(lines[-1]) if lines else {}
    except json.JSONDecodeError:
        answer = {}
    if answer.get("ok"):
        return None
    return str(answer.get("reason", f"the probe exited with status {done.returncode}"))


@cache
def offscreen_backend() -> str:
    """The ``MUJOCO_GL`` backend this process draws with, set in its environment."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        if chosen not in (*BACKENDS, "glfw"):
            raise RenderUnavailable(f"MUJOCO_GL={chosen} is not one of egl, osmesa, glfw")
        return chosen
    failures = []
    for backend in BACKENDS:
        reason = probe_backend(backend)
        if reason is None:
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
        failures.append(f"{backend}: {reason}")
    raise RenderUnavailable(
        f"no offscreen OpenGL for MuJoCo here ({'; '.join(failures)}); install {DEBIAN_PACKAGES}"
    )


def seconds_per_step(env: Any, model: Any) -> float:
    """Simulated seconds per step of a MuJoCo env, so that its film plays in real time:
    gymnasium's ``dt`` where the env has one, else the model's timestep times the env's
    frame skip (CartPoleGoal keeps it in its ``params``)."""
    dt = getattr(env, "dt", None)
    if dt is not None:
        return float(dt)
    skip: Any = getattr(env, "frame_skip", None)
    if skip is None:
        skip = getattr(getattr(env, "params", None), "frame_skip", 1)
    return float(model.opt.timestep) * int(skip)


class FilmedTask:
    """A task behind the episode loop's ``ArrayEnv`` protocol that keeps a picture of the
    simulation after its reset and after every step (``frames``)."""

    def __init__(self, task: GymTask, width: int = 256, height: int = 256) -> None:
        import mujoco

        env: Any = task.env.unwrapped
        model, data = getattr(env, "model", None), getattr(env, "data", None)
        if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
            raise RenderUnavailable(f"task '{task.env_id}' is not simulated by MuJoCo")
        backend = offscreen_backend()
        from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

        # The offscreen buffer must hold the picture; the model's default may be smaller.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        try:
            self._viewer = OffScreenViewer(model, data, width, height)
        except Exception as exc:  # the GL library's own errors
            raise RenderUnavailable(f"MUJOCO_GL={backend} cannot draw: {exc}") from None
        camera = getattr(getattr(env, "mujoco_renderer", None), "default_cam_config", None)
        if camera is None:  # the whole model, a little from above (CartPoleGoal)
            camera = {"distance": 1.5 * model.stat.extent, "elevation": -10.0}
            camera["lookat"] = model.stat.center
        if model.nlight == 0:  # a model without lights is lit by the headlight alone
            model.vis.headlight.ambient[:] = 0.5
            model.vis.headlight.diffuse[:] = 0.6
        for key, value in camera.items():
            if key == "lookat":
                self._viewer.cam.lookat[:] = value
            else:
                setattr(self._viewer.cam, key, value)
        # gymnasium-robotics moves its goal marker only when asked to draw (a private
        # hook that its own render() calls first); without it the marker stays put.
        self._before_drawing = getattr(env, "_render_callback", None)
        self.task = task
        self.frames: list[np.ndarray] = []
        self.seconds_per_step = seconds_per_step(env, model)

    def _picture(self) -> np.ndarray:
        if self._before_drawing is not None:
            self._before_drawing()
        self._viewer.make_context_current()
        return np.array(self._viewer.render(render_mode="rgb_array"), np.uint8)

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        split = self.task.reset(seed)
        self.frames = [self._picture()]
        return split

    def step(self, action: np.ndarray) -> StepResult:
        result = self.task.step(action)
        self.frames.append(self._picture())
        return result

    def close(self) -> None:
        """Free the GL context now (at interpreter exit the GL library may be gone)."""
        self._viewer.close()


def write_gif(
    frames: Sequence[np.ndarray],
    path: Path,
    seconds_per_frame: float,
    guide_acted: Sequence[bool] = (),
) -> Path:
    """An animated GIF that loops, written atomically. Frame ``t + 1`` follows step ``t``;
    where ``guide_acted[t]``, it gets an orange border."""
    from PIL import Image, ImageDraw

    if len(frames) < 2:
        raise ValueError("an animation needs at least two frames")
    pictures = []
    for i, frame in enumerate(frames):
        picture = Image.fromarray(frame)
        if 0 < i <= len(guide_acted) and guide_acted[i - 1]:
            w, h = picture.size
            ImageDraw.Draw(picture).rectangle((0, 0, w - 1, h - 1), outline=GUIDE_COLOUR, width=4)
        pictures.append(picture)
    # GIF frame times are in hundredths of a second.
    milliseconds = max(20, round(seconds_per_frame * 100) * 10)
    tmp = path.with_name(path.name + ".tmp")
    pictures[0].save(
        tmp, format="GIF", save_all=True, append_images=pictures[1:], duration=milliseconds, loop=0
    )
    os.replace(tmp, path)
    return path
