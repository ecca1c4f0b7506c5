"""Policy configuration and presets (frozen dataclasses; presets in a plain dict with "did you mean")."""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field


class PolicyConfigError(ValueError):
    """A bad policy configuration or preset name (the application turns it into exit code 2)."""


@dataclass(frozen=True, kw_only=True)
class BackboneConfig:
    """A tiny Qwen3-VL built in code (`path=None`), or real weights loaded from a local folder."""

    path: str | None = None
    hidden_size: int = 128
    layers: int = 4
    heads: int = 4
    kv_heads: int = 2
    head_dim: int = 32
    intermediate_size: int = 256
    vision_depth: int = 2
    vision_hidden: int = 64
    patch_size: int = 16
    image_size: tuple[int, int] = (96, 128)  # each view is resized to this before patching (H, W)

    def __post_init__(self) -> None:
        if self.path is None:
            if self.head_dim % 2 or self.heads % self.kv_heads:
                raise PolicyConfigError("head_dim must be even and heads a multiple of kv_heads.")
            h, w = self.image_size
            if h % (2 * self.patch_size) or w % (2 * self.patch_size):
                raise PolicyConfigError(f"image_size {self.image_size} must be a multiple of 2 x patch_size.")


LANES = ("image", "state")


@dataclass(frozen=True, kw_only=True)
class PolicyConfig:
    """horizon H: actions per chunk; expert: 'pruned' keeps every other LLM layer (paper Sec. 3.2), 'full' all.

    rtc_max_delay: training-time RTC draws the committed prefix length d uniformly from 0..rtc_max_delay
    (paper Sec. 3.3); it must stay below the horizon.

    lane: 'image' conditions on the cameras and the instruction through the Qwen3-VL backbone; 'state' on the
    joint state and `keypoints` garment keypoint positions (privileged simulator state) through a small
    decoder of the backbone's text structure, for experiments on a CPU. Both feed the same action expert.
    """

    name: str = "tiny"
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    state_dim: int = 14
    action_dim: int = 14
    horizon: int = 50
    expert: str = "pruned"
    init_expert_from_backbone: bool = False
    denoise_steps: int = 10
    rtc_max_delay: int = 20
    cameras: tuple[str, ...] = ("top", "left_wrist", "right_wrist")
    max_text_tokens: int = 48
    lane: str = "image"
    keypoints: int = 0
    instruction_token: bool = False  # the state lane also reads the instruction (one checkpoint, many tasks)

    def __post_init__(self) -> None:
        if self.lane not in LANES:
            raise PolicyConfigError(f"lane must be one of {', '.join(LANES)}, not {self.lane!r}.")
        if self.lane == "state" and (self.keypoints < 1 or self.cameras or self.backbone.path is not None):
            raise PolicyConfigError("the state lane needs keypoints >= 1, no cameras and no backbone weights.")
        if self.lane == "image" and (self.keypoints or not self.cameras or self.instruction_token):
            raise PolicyConfigError("the image lane needs cameras, takes no keypoints and reads its instruction "
                                    "through the backbone (no instruction_token).")
        if self.expert not in ("pruned", "full"):
            raise PolicyConfigError(f"expert must be 'pruned' or 'full', not {self.expert!r}.")
        if not 0 <= self.rtc_max_delay < self.horizon:
            raise PolicyConfigError(f"rtc_max_delay {self.rtc_max_delay} must be in [0, horizon={self.horizon}).")
        if self.denoise_steps < 1:
            raise PolicyConfigError("denoise_steps must be at least 1.")

    def aligned_layers(self, backbone_layers: int) -> list[int]:
        """Backbone layer each expert layer attends to: every other one (pruned) or all of them (full)."""
        step = 2 if self.expert == "pruned" else 1
        return list(range(0, backbone_layers, step))


PRESETS: dict[str, PolicyConfig] = {
    "tiny": PolicyConfig(),
    # The low-dimensional lane: the same kind of expert, half as wide, on the joint state and the nine keypoints
    # of the garment, sampled in 5 Euler steps: a CPU runs a chain in minutes (docs/policy.md). Training turns
    # its instruction token on where the dataset holds several tasks (hgdagger/training.py).
    "state": PolicyConfig(name="state", lane="state", keypoints=9, cameras=(), denoise_steps=5,
                          backbone=BackboneConfig(hidden_size=64, heads=2, kv_heads=1, head_dim=32,
                                                  intermediate_size=128)),
    # The state lane at the tiny preset's width: twice the state preset's, for a learner that must fit both
    # the demonstrations and the operator's recoveries.
    "state-wide": PolicyConfig(name="state-wide", lane="state", keypoints=9, cameras=(), denoise_steps=5),
    # The paper's scale: real Qwen3-VL weights from a local folder (no hub access at run time).
    "qwen3vl-2b": PolicyConfig(name="qwen3vl-2b", backbone=BackboneConfig(path="models/Qwen3-VL-2B-Instruct"),
                               init_expert_from_backbone=True),
    "qwen3vl-4b": PolicyConfig(name="qwen3vl-4b", backbone=BackboneConfig(path="models/Qwen3-VL-4B-Instruct"),
                               init_expert_from_backbone=True),
}


def get_preset(name: str) -> PolicyConfig:
    if name not in PRESETS:
        close = difflib.get_close_matches(name, PRESETS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise PolicyConfigError(f"unknown policy preset {name!r}.{hint} Valid: {', '.join(PRESETS)}.")
    return PRESETS[name]
