"""The env's C++ extension (``csrc/``): its sources, its lazy build and its op namespace
``torch.ops.robodreamer_env``, and the addresses of the MuJoCo functions it calls.

One extension holds two parts of the env step: the post-physics terms of
:class:`~robodreamer.envs.fused.FusedTerms` (``csrc/post_physics.cpp``) and the physics step of
:class:`~robodreamer.envs.physics.MujocoBatch` (``csrc/step_worlds.cpp``); ``csrc/g1_common.h``
holds what both sources share (sizes, quaternion helpers, the RobotState row). Bump
``_KERNEL_VERSION`` when a source or the header changes an op: the build cache hashes the
``.cpp`` files, not the header.

The extension is compiled on first use by :func:`robodreamer.utils.native.build_extension`
(~20 s once, then cached in ``TORCH_EXTENSIONS_DIR``); ``ROBODREAMER_FUSED_ENV=0`` turns it
off. This module only builds it: each user checks the ops it calls once per process before it
uses them (``robodreamer.envs.fused``: the terms against the PyTorch terms;
``robodreamer.envs.physics``: the step against ``mujoco.rollout``), and falls back to its
pure-Python path if the build or its check fails.

The C++ needs no MuJoCo header or link: it receives the addresses of the MuJoCo functions
(:data:`MUJOCO_FUNCTIONS`, from the library the ``mujoco`` module loaded) and of the ``MjData``
buffers it works in.
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os

import mujoco
import torch

from robodreamer.utils.native import LazyOps, OpsUnavailable, build_extension

_KERNEL_VERSION = 3
_CSRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "csrc")
#: the kernel's sources (one extension, one op namespace) and the header they share
_SOURCES = tuple(os.path.join(_CSRC, f) for f in ("post_physics.cpp", "step_worlds.cpp"))
_HEADERS = (os.path.join(_CSRC, "g1_common.h"),)
#: the MuJoCo functions the kernel calls, by address (``mujoco_function_addresses``)
MUJOCO_FUNCTIONS = ("mj_setState", "mj_getState", "mj_step", "mj_kinematics", "mj_comPos", "mj_comVel")


def _mujoco_library_path() -> str:
    """The libmujoco shared library the ``mujoco`` module has loaded."""
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                path = line.split()[-1] if line.strip() else ""
                if "/libmujoco.so" in path and os.path.isfile(path):
                    return path
    except OSError:
        pass
    found = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*")))
    if not found:
        raise FileNotFoundError("libmujoco shared library not found next to the mujoco module")
    return found[0]


@functools.cache
def mujoco_function_addresses() -> dict[str, int]:
    """Addresses of the :data:`MUJOCO_FUNCTIONS` in the loaded libmujoco (looked up once per process)."""
    lib = ctypes.CDLL(_mujoco_library_path())
    return {name: ctypes.cast(getattr(lib, name), ctypes.c_void_p).value for name in MUJOCO_FUNCTIONS}


def _build():
    build_extension(
        "robodreamer_env",
        _KERNEL_VERSION,
        _SOURCES,
        cflags=["-O3", "-fno-math-errno"],
        include_paths=[_CSRC],
        headers=_HEADERS,
    )
    return torch.ops.robodreamer_env


#: the op namespace, built on first use (``ROBODREAMER_FUSED_ENV=0``: never)
_OPS = LazyOps(_build, "ROBODREAMER_FUSED_ENV", "fused env kernel unavailable; the env uses the PyTorch terms (slower)")


def env_ops():
    """The kernel's op namespace (``torch.ops.robodreamer_env``), built on first call, not yet
    checked (its users check the ops they call); None if the build failed or is switched off
    (:func:`kernel_status` says why)."""
    return _OPS.get()


def kernel_status() -> str:
    """'ok' or the reason the kernel is not built (builds it first)."""
    return _OPS.status()


def require_env_ops():
    """The kernel's op namespace, or :class:`~robodreamer.utils.native.OpsUnavailable` with
    :func:`kernel_status`'s reason: the build of a user's checked loader (a ``LazyOps``), which
    then records the reason without a second warning."""
    ops = _OPS.get()
    if ops is None:
        raise OpsUnavailable(str(_OPS.error))
    return ops
