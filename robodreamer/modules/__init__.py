"""Policy, critic and sequence backbones (Mamba with a fused CPU kernel, MLP, Transformer, GRU, LSTM)."""

from robodreamer.modules.backbones import (
    BACKBONES,
    ROLE_D_MODEL,
    Backbone,
    GRUBackbone,
    LSTMBackbone,
    MambaBackbone,
    MLPBackbone,
    TransformerBackbone,
    make_backbone,
    param_count,
)
from robodreamer.modules.critic import Critic, make_critic
from robodreamer.modules.mamba import Mamba, MambaLayerState, MambaMixer, RMSNorm, native_available, native_status
from robodreamer.modules.normalization import RunningNorm
from robodreamer.modules.policy import (
    TemporalPolicy,
    make_acting_module,
    make_policy_module,
    make_ppo_actor,
    make_ppo_collection_actor,
)

__all__ = [
    "BACKBONES",
    "ROLE_D_MODEL",
    "Backbone",
    "GRUBackbone",
    "LSTMBackbone",
    "MambaBackbone",
    "MLPBackbone",
    "TransformerBackbone",
    "make_backbone",
    "param_count",
    "Critic",
    "make_critic",
    "Mamba",
    "MambaLayerState",
    "MambaMixer",
    "RMSNorm",
    "native_available",
    "native_status",
    "RunningNorm",
    "TemporalPolicy",
    "make_policy_module",
    "make_acting_module",
    "make_ppo_actor",
    "make_ppo_collection_actor",
]
