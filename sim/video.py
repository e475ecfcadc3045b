"""Watching a run: an off-screen MP4 recorder and MuJoCo's interactive viewer.

Both are ``on_step`` callbacks of :meth:`sim.loop.Simulation.run`. Off-screen rendering needs an
OpenGL context without a display: set ``MUJOCO_GL=egl`` (or ``osmesa``) before MuJoCo is imported
(``mcts-gait run --video`` does). Writing MP4 needs ``imageio[ffmpeg]`` (the ``video`` extra).
"""

from __future__ import annotations

import os
import time
import warnings

import mujoco
import numpy as np


def _tracking_camera(body: int) -> mujoco.MjvCamera:
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    camera.trackbodyid = body
    camera.distance, camera.azimuth, camera.elevation = 1.8, 135.0, -20.0
    return camera


def _scene_options() -> mujoco.MjvOption:
    options = mujoco.MjvOption()
    options.geomgroup[:4] = 1             # the primitive collision geoms are the robot's body
    return options


class VideoRecorder:
    """Renders the simulation at ``fps`` with a camera tracking ``body`` and writes an MP4.

    Use as ``on_step``; call :meth:`close` to finish the file.
    """

    def __init__(self, model: mujoco.MjModel, body: int, path: str, fps: int = 30,
                 size: tuple[int, int] = (480, 640)):
        try:
            import imageio.v2 as imageio
        except ImportError as err:
            raise RuntimeError("--video needs imageio with ffmpeg: pip install "
                               "'mcts-gait[video]'") from err
        try:
            self.renderer = mujoco.Renderer(model, *size)
        except Exception as err:
            raise RuntimeError(f"off-screen rendering failed ({err}); set MUJOCO_GL=egl or "
                               "MUJOCO_GL=osmesa before starting") from err
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self.writer = imageio.get_writer(path, fps=fps, codec="libx264", quality=7,
                                         macro_block_size=16)
        self.path, self.period, self.next_time = path, 1.0 / fps, 0.0
        self.camera, self.options = _tracking_camera(body), _scene_options()

    def __call__(self, simulation) -> None:
        data = simulation.data
        if data.time + 1e-9 < self.next_time:
            return
        self.next_time += self.period
        self.renderer.update_scene(data, self.camera, self.options)
        with warnings.catch_warnings():      # the writer forks ffmpeg once, which execs at once
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            self.writer.append_data(np.asarray(self.renderer.render()))

    def close(self) -> str:
        self.writer.close()
        self.renderer.close()
        return self.path


class Viewer:
    """MuJoCo's passive interactive viewer, synced at ``fps`` and slowed to real time at most."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, body: int, fps: int = 60):
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise RuntimeError("--viewer needs a display (DISPLAY is not set); use --video to "
                               "render off-screen instead")
        import mujoco.viewer
        self.handle = mujoco.viewer.launch_passive(model, data)
        self.handle.cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.handle.cam.trackbodyid = body
        self.period, self.next_time = 1.0 / fps, 0.0
        self.wall_start, self.sim_start = time.perf_counter(), None

    def __call__(self, simulation) -> None:
        now = simulation.data.time
        if now + 1e-9 < self.next_time or not self.handle.is_running():
            return
        self.next_time += self.period
        if self.sim_start is None:
            self.sim_start = now
        ahead = (now - self.sim_start) - (time.perf_counter() - self.wall_start)
        if ahead > 0:
            time.sleep(ahead)
        self.handle.sync()

    def close(self) -> None:
        self.handle.close()
