"""Offscreen rendering of rollouts to a GIF (or MP4 with imageio-ffmpeg), shared by
``robodreamer evaluate --video`` and the deployment runner (``robodreamer play --video``).

Headless: :class:`OffscreenRenderer` creates its own EGL (or OSMesa) context when
``MUJOCO_GL`` is unset and there is no display, so it works even when ``mujoco`` was
imported before anything could set the variable. On this kind of machine (no display, Mesa
installed) EGL works; ``osmesa`` fails (no OSMesa library) and ``glfw`` needs a display.

:func:`render_rollout` renders env 0 of the evaluation env of a protocol (same transforms and
policy wrapper as the metrics), from a camera tracking the pelvis.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def display_available() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def visual_model():
    from dataclasses import replace

    from robodreamer.assets import G1ModelConfig, load_g1_model

    return load_g1_model(replace(G1ModelConfig(), visuals=True))


class OffscreenRenderer:
    """RGB frames of a model without a window.

    Backend: ``MUJOCO_GL`` if set (``egl`` / ``osmesa``: an explicit context from
    ``mujoco.egl`` / ``mujoco.osmesa``; ``glfw``: ``mujoco.Renderer``), else ``glfw`` with a
    display and EGL without one. The explicit context is created here, so this works even when
    ``mujoco`` was imported before ``MUJOCO_GL`` could be set (the CLI imports it early).
    """

    def __init__(self, model, height: int, width: int):
        import importlib

        import mujoco

        self.model, self.h, self.w = model, int(height), int(width)
        backend = os.environ.get("MUJOCO_GL", "").lower().strip() or ("glfw" if display_available() else "egl")
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.w)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.h)
        self._renderer = self._ctx = None
        try:
            if backend in ("egl", "osmesa"):
                self._ctx = importlib.import_module(f"mujoco.{backend}").GLContext(self.w, self.h)
                self._ctx.make_current()
                self._scene = mujoco.MjvScene(model, maxgeom=10000)
                self._opt, self._pert = mujoco.MjvOption(), mujoco.MjvPerturb()
                self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
                mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
                self._rect = mujoco.MjrRect(0, 0, self.w, self.h)
            else:
                self._renderer = mujoco.Renderer(model, self.h, self.w)
        except Exception as exc:  # no usable OpenGL backend
            raise RuntimeError(
                f"offscreen rendering with MUJOCO_GL={backend!r} failed ({exc}); EGL (libEGL) works on "
                "this project's machines, OSMesa needs libosmesa6"
            ) from exc
        self.backend = backend

    def render(self, data, camera, ghost=None) -> np.ndarray:
        """RGB (h, w, 3) of ``data`` from ``camera``; ``ghost`` (another MjData of the same model,
        e.g. the reference pose) is drawn into the same scene, translucent blue."""
        import mujoco

        if self._renderer is not None:
            self._renderer.update_scene(data, camera=camera)
            if ghost is not None:
                self._add_ghost(ghost, self._renderer.scene, mujoco.MjvOption())
            return self._renderer.render().copy()
        self._ctx.make_current()
        mujoco.mjv_updateScene(self.model, data, self._opt, self._pert, camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        if ghost is not None:
            self._add_ghost(ghost, self._scene, self._opt)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        rgb = np.empty((self.h, self.w, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(rgb, None, self._rect, self._con)
        return np.flipud(rgb).copy()

    def _add_ghost(self, ghost, scene, opt) -> None:
        import mujoco

        first = scene.ngeom
        mujoco.mjv_addGeoms(self.model, ghost, opt, mujoco.MjvPerturb(), mujoco.mjtCatBit.mjCAT_DYNAMIC, scene)
        for i in range(first, scene.ngeom):
            scene.geoms[i].rgba[:] = (0.3, 0.55, 1.0, 0.35)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        if self._ctx is not None:
            self._con.free()
            self._ctx.free()
            self._ctx = None


class VideoRecorder:
    """Offscreen frames of world 0 (tracking camera on the pelvis) written at ``close``. With
    ``reference_ghost`` (and an env with a motion library) the reference pose of the frame the
    robot is tracking is drawn beside it as a translucent blue ghost."""

    def __init__(
        self, env, path: str, fps: float, size: tuple[int, int], control_dt: float, reference_ghost: bool = True
    ):
        import mujoco

        suffix = os.path.splitext(path)[1].lower()
        if suffix not in (".gif", ".mp4"):
            raise ValueError(f"video path must end in .gif or .mp4, got {path!r}")
        self.env, self.path, self.fps, self.suffix = env, path, float(fps), suffix
        self.model = visual_model()
        self.data = mujoco.MjData(self.model)
        self.renderer = OffscreenRenderer(self.model, *size)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.camera.trackbodyid = self.model.body("pelvis").id
        self.camera.distance, self.camera.elevation, self.camera.azimuth = 3.0, -15.0, 135.0
        self.every = max(1, int(round(1.0 / (self.fps * control_dt))))
        self.fps = 1.0 / (self.every * control_dt)
        self.frames: list[np.ndarray] = []
        self._count = 0
        self.ghost = mujoco.MjData(self.model) if reference_ghost and hasattr(env, "motion") else None

    def capture(self) -> None:
        import mujoco

        self._count += 1
        if (self._count - 1) % self.every:
            return
        self.data.qpos[:] = self.env.physics.qpos[0]
        mujoco.mj_forward(self.model, self.data)
        if self.ghost is not None:  # the frame world 0's state was scored against (its observation looks one ahead)
            env = self.env
            frame = (env.frames[:1] - 1).clamp_min(0)
            ref = env.motion.get_frames(env.clip_ids[:1], frame)
            self.ghost.qpos[:] = (
                torch.cat((ref.body_pos_w[0, 0], ref.body_quat_w[0, 0], ref.joint_pos[0])).double().numpy()
            )
            mujoco.mj_forward(self.model, self.ghost)
        self.frames.append(self.renderer.render(self.data, self.camera, self.ghost))

    def close(self) -> None:
        self.renderer.close()
        if not self.frames:
            return
        if self.suffix == ".gif":
            from PIL import Image

            imgs = [Image.fromarray(f) for f in self.frames]
            imgs[0].save(self.path, save_all=True, append_images=imgs[1:], duration=int(round(1000 / self.fps)), loop=0)
        else:
            try:
                import imageio.v2 as imageio
            except ImportError as exc:
                raise RuntimeError(
                    "writing .mp4 needs imageio with ffmpeg (pip install imageio[ffmpeg]); or use a .gif path"
                ) from exc
            imageio.mimwrite(self.path, self.frames, fps=self.fps)


@torch.no_grad()
def render_rollout(
    kind: str,
    policy,
    protocol: str,
    cfg,
    history: int,
    path: str | Path,
    seconds: float = 5.0,
    width: int = 320,
    height: int = 240,
    fps: int = 25,
) -> Path:
    """Roll env 0 for up to ``seconds`` and write ``path`` (.gif; .mp4 needs imageio-ffmpeg)."""
    from robodreamer.evaluation.protocols import make_eval_policy, make_policy_eval_env

    env, in_keys = make_policy_eval_env(replace(cfg, num_envs=1, episode_s=seconds), kind, protocol, history, policy)
    module = make_eval_policy(kind, policy, protocol, in_keys)
    base = env.base_env
    try:
        video = VideoRecorder(base, str(path), fps, (height, width), base.cfg.step_dt)
        try:
            td = env.reset()
            for _ in range(base.cfg.max_episode_steps):
                video.capture()
                td = module(td)
                td, td_root = env.step_and_maybe_reset(td)
                if bool(td.get(("next", "done")).any()):
                    break
                td = td_root
        finally:
            video.close()
    finally:
        env.close()
    return Path(path)
