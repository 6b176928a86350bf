"""Reference motions: clips, file formats, 50 Hz conversion with FK, the batched library,
built-in procedural clips and the stability filter. See ``docs/motion.md``."""

from robodreamer.motion.builtin import BUILTIN_CLIPS, DEFAULT_CLIP, builtin_clip
from robodreamer.motion.clip import CANONICAL_FPS, MotionClip, MotionFormatError
from robodreamer.motion.convert import clip_from_qpos
from robodreamer.motion.filter import FilterReport, motion_filter
from robodreamer.motion.io import load_motion, save_csv, save_gmr_pickle, save_motion
from robodreamer.motion.library import MotionFrames, MotionLibrary, expand_clip_spec, resolve_motion_spec

__all__ = [
    "BUILTIN_CLIPS",
    "CANONICAL_FPS",
    "DEFAULT_CLIP",
    "FilterReport",
    "MotionClip",
    "MotionFormatError",
    "MotionFrames",
    "MotionLibrary",
    "builtin_clip",
    "clip_from_qpos",
    "expand_clip_spec",
    "load_motion",
    "motion_filter",
    "resolve_motion_spec",
    "save_csv",
    "save_gmr_pickle",
    "save_motion",
]
