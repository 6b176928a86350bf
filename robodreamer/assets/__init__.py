"""Robot asset: the Unitree G1 model, its constants and the scene builder."""

from robodreamer.assets import g1_constants
from robodreamer.assets.g1 import (
    AssetNotFoundError,
    G1ModelConfig,
    build_g1_spec,
    g1_asset_dir,
    load_g1_model,
    soft_joint_limits,
)

__all__ = [
    "AssetNotFoundError",
    "G1ModelConfig",
    "build_g1_spec",
    "g1_asset_dir",
    "g1_constants",
    "load_g1_model",
    "soft_joint_limits",
]
