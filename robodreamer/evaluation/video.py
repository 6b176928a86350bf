"""Offscreen rendering of an evaluation rollout to a GIF (or MP4 with imageio-ffmpeg).

Headless: MuJoCo's offscreen renderer needs an OpenGL platform. On this kind of machine
(no display, Mesa installed) ``MUJOCO_GL=egl`` works; ``osmesa`` and ``glfw`` do not
(measured: osmesa lacks PyOpenGL's OSMesa binding, glfw needs a display). The variable
must be set before ``mujoco`` is imported, so :func:`render_rollout` sets it when unset
and ``mujoco`` has not been imported yet, and otherwise says what to do.

The rollout is env 0 of the evaluation env of the given protocol (same transforms and
policy wrapper as the metrics), rendered from a camera tracking the pelvis.
"""

from __future__ import annotations

import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def _ensure_gl() -> None:
    if "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules:
        os.environ["MUJOCO_GL"] = "egl"


@torch.no_grad()
def render_rollout(kind: str, policy, protocol: str, cfg, history: int, path: str | Path, seconds: float = 5.0,
                   width: int = 320, height: int = 240, fps: int = 25) -> Path:
    """Roll env 0 for up to ``seconds`` and write ``path`` (.gif; .mp4 needs imageio-ffmpeg)."""
    _ensure_gl()
    import mujoco

    from robodreamer.assets import load_g1_model
    from robodreamer.evaluation.protocols import make_eval_env, make_eval_policy

    path = Path(path)
    if path.suffix not in (".gif", ".mp4"):
        raise ValueError(f"video path must end in .gif or .mp4, got {path}")
    ecfg = replace(cfg, num_envs=1, episode_s=seconds)
    env, in_keys = make_eval_env(ecfg, kind, protocol, history)
    module = make_eval_policy(kind, policy, protocol, in_keys)
    base = env.base_env
    model = load_g1_model(replace(base.cfg.model, visuals=True))
    data = mujoco.MjData(model)
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as exc:  # no GL platform
        raise RuntimeError(f"offscreen rendering failed ({exc}); set MUJOCO_GL=egl (or osmesa) before starting "
                           "Python, with Mesa/EGL installed") from exc
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = 1
    cam.distance, cam.elevation, cam.azimuth = 3.0, -15.0, 135.0
    every = max(1, round(1.0 / (fps * base.cfg.step_dt)))
    frames = []
    td = env.reset()
    for t in range(base.cfg.max_episode_steps):
        if t % every == 0:
            data.qpos[:] = base.physics.qpos[0]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=cam)
            frames.append(renderer.render().copy())
        td = module(td)
        td, td_root = env.step_and_maybe_reset(td)
        if bool(td.get(("next", "done")).any()):
            break
        td = td_root
    renderer.close()
    env.close()
    _write(frames, path, fps=round(1.0 / (every * base.cfg.step_dt)))
    return path


def _write(frames: list[np.ndarray], path: Path, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mp4":
        try:
            import imageio.v2 as imageio
        except ImportError as exc:
            raise RuntimeError("MP4 needs `pip install imageio imageio-ffmpeg`; use a .gif path instead") from exc
        imageio.mimsave(path, frames, fps=fps)
        return
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
