"""The flow-matching VLA policy (DeMaVLA-style). Imports only torch, transformers, numpy and safetensors."""

from policy.config import PRESETS, BackboneConfig, PolicyConfig, PolicyConfigError, get_preset
from policy.flow import PREFIX_TIME, flow_loss, sample_actions, token_times
from policy.model import VLAPolicy

__all__ = ["PRESETS", "PREFIX_TIME", "BackboneConfig", "PolicyConfig", "PolicyConfigError", "VLAPolicy",
           "flow_loss", "get_preset", "sample_actions", "token_times"]
