"""The VLA: a Qwen3-VL backbone and a layer-aligned, pruned action expert (paper Sec. 3.2).

Shapes (B batch, V views, P prefix tokens, H horizon, A action dim, D expert width = backbone width):

    images (B, V, h, w, 3) uint8 + instruction ids (B, T)
      -> backbone (Qwen3-VL, causal)             -> per layer l: keys/values (B, kv_heads, P, head_dim)
    state (B, S) -> linear                        -> 1 state token (B, 1, D)
    noisy actions (B, H, A), times (B, H)         -> H action tokens (B, H, D)
    expert layer j (a Qwen3-VL decoder layer)     attends to [prefix K/V of backbone layer aligned[j], own K/V]
      -> final norm -> linear                     -> velocity (B, H, A)

The pruned expert keeps every other layer: aligned = [0, 2, 4, ...]; the output of one retained layer goes
straight into the next retained one. The full expert (`expert="full"`) keeps all L, for comparison.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from transformers import Qwen3VLConfig, Qwen3VLModel
from transformers.models.qwen3_vl.modeling_qwen3_vl import (
    Qwen3VLTextDecoderLayer,
    Qwen3VLTextModel,
    Qwen3VLTextRMSNorm,
    Qwen3VLTextRotaryEmbedding,
    apply_rotary_pos_emb,
)

from policy.config import PolicyConfig, PolicyConfigError
from policy.tokenizer import ByteTokenizer

TEMPORAL_PATCH = 2
MERGE = 2


def tiny_qwen3vl_config(cfg: PolicyConfig, tok: ByteTokenizer) -> Qwen3VLConfig:
    b = cfg.backbone
    quarter = b.head_dim // 2
    section = [quarter - 2 * (quarter // 3), quarter // 3, quarter // 3]  # sums to head_dim / 2
    grid = (b.image_size[0] // b.patch_size) * (b.image_size[1] // b.patch_size)
    return Qwen3VLConfig(
        text_config=dict(vocab_size=tok.vocab_size, hidden_size=b.hidden_size, intermediate_size=b.intermediate_size,
                         num_hidden_layers=b.layers, num_attention_heads=b.heads, num_key_value_heads=b.kv_heads,
                         head_dim=b.head_dim, max_position_embeddings=4096, rms_norm_eps=1e-6,
                         rope_scaling={"rope_type": "default", "mrope_section": section, "mrope_interleaved": True}),
        vision_config=dict(depth=b.vision_depth, hidden_size=b.vision_hidden, intermediate_size=2 * b.vision_hidden,
                           num_heads=2, patch_size=b.patch_size, spatial_merge_size=MERGE,
                           temporal_patch_size=TEMPORAL_PATCH, out_hidden_size=b.hidden_size,
                           num_position_embeddings=max(16, int(math.ceil(math.sqrt(grid))) ** 2),
                           deepstack_visual_indexes=[b.vision_depth - 1]),
        image_token_id=tok.image_id, video_token_id=tok.video_id, vision_start_token_id=tok.vision_start_id,
        vision_end_token_id=tok.vision_end_id,
    )


def patchify(images: torch.Tensor, patch: int) -> torch.Tensor:
    """(N, 3, h, w) floats -> (N * gh * gw, 3 * 2 * patch * patch) in Qwen-VL's patch order (2x2 merge blocks)."""
    n, c, h, w = images.shape
    gh, gw = h // patch, w // patch
    x = images.unsqueeze(1).expand(n, TEMPORAL_PATCH, c, h, w)
    x = x.reshape(n, TEMPORAL_PATCH, c, gh // MERGE, MERGE, patch, gw // MERGE, MERGE, patch)
    x = x.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)
    return x.reshape(n * gh * gw, c * TEMPORAL_PATCH * patch * patch)


class Prefix:
    """The backbone's output the expert conditions on: per-layer K/V, the prefix mask, the next position."""

    def __init__(self, keys: list[torch.Tensor], values: list[torch.Tensor], mask: torch.Tensor,
                 next_position: torch.Tensor) -> None:
        self.keys, self.values, self.mask, self.next_position = keys, values, mask, next_position

    def repeat(self, k: int) -> Prefix:
        """Each example's prefix k times in a row (batch B -> B * k), for k noise draws per observation."""
        def rep(x: torch.Tensor) -> torch.Tensor:
            return x.repeat_interleave(k, dim=0)

        return Prefix([rep(x) for x in self.keys], [rep(x) for x in self.values], rep(self.mask),
                      rep(self.next_position))


class Backbone(nn.Module):
    """Qwen3-VL: three views and the instruction -> prefix K/V of every layer, in one pass.

    `tiny`: built in code with the byte tokenizer and Qwen-VL's patch layout. With `backbone.path`: the
    weights, processor and tokenizer of a local Qwen3-VL folder (`from_pretrained(..., local_files_only=True)`).
    """

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.tok = ByteTokenizer(max_length=cfg.max_text_tokens)
        self.processor = None
        if cfg.backbone.path is not None:
            path = Path(cfg.backbone.path)
            if not (path / "config.json").exists():
                raise PolicyConfigError(f"no Qwen3-VL weights at {path} (config.json is missing); put the model "
                                        "folder there, or use the 'tiny' preset.")
            from transformers import AutoProcessor

            self.processor = AutoProcessor.from_pretrained(path, local_files_only=True)
            self.model = Qwen3VLModel.from_pretrained(path, local_files_only=True)
            self.qwen_config = self.model.config
        else:
            self.qwen_config = tiny_qwen3vl_config(cfg, self.tok)
            self.model = Qwen3VLModel(self.qwen_config)
        b = cfg.backbone
        self.tokens_per_view = (b.image_size[0] // b.patch_size) * (b.image_size[1] // b.patch_size) // MERGE**2
        self.register_buffer("pixel_mean", torch.tensor([0.5, 0.5, 0.5]).view(1, 3, 1, 1), persistent=False)

    @property
    def text_config(self):
        return self.qwen_config.text_config

    def _tiny_inputs(self, images: torch.Tensor, instructions: list[str]) -> dict:
        bsz, views = images.shape[:2]
        b, t = self.cfg.backbone, self.tok
        x = images.reshape(bsz * views, *images.shape[2:]).permute(0, 3, 1, 2).float() / 255.0
        x = F.interpolate(x, size=b.image_size, mode="bilinear", align_corners=False, antialias=True)
        pixels = patchify((x - self.pixel_mean) / 0.5, b.patch_size).to(self.model.dtype)
        grid = torch.tensor([[1, b.image_size[0] // b.patch_size, b.image_size[1] // b.patch_size]] * (bsz * views),
                            device=images.device)
        ids, text_mask = (torch.from_numpy(a).to(images.device) for a in t.encode(instructions))
        block = [t.vision_start_id] + [t.image_id] * self.tokens_per_view + [t.vision_end_id]
        vision = torch.tensor(block * views, dtype=torch.long, device=images.device).expand(bsz, -1)
        mask = torch.cat([torch.ones_like(vision, dtype=torch.bool), text_mask], dim=1)
        return {"input_ids": torch.cat([vision, ids], dim=1), "attention_mask": mask, "pixel_values": pixels,
                "image_grid_thw": grid}

    def _processor_inputs(self, images: torch.Tensor, instructions: list[str]) -> dict:
        p = self.processor
        block = f"{p.vision_start_token}{p.image_token}{p.vision_end_token}"
        views = images.shape[1]
        arrays = [[images[i, v].cpu().numpy() for v in range(views)] for i in range(images.shape[0])]
        out = p(text=[block * views + text for text in instructions], images=arrays, return_tensors="pt",
                padding=True)
        return {"input_ids": out["input_ids"].to(images.device),
                "attention_mask": out["attention_mask"].to(images.device).bool(),
                "pixel_values": out["pixel_values"].to(images.device, self.model.dtype),
                "image_grid_thw": out["image_grid_thw"].to(images.device)}

    def forward(self, images: torch.Tensor, instructions: list[str]) -> Prefix:
        """images (B, V, h, w, 3) uint8 and B instructions -> the prefix."""
        inputs = (self._processor_inputs if self.processor is not None else self._tiny_inputs)(images, instructions)
        mask = inputs["attention_mask"]
        position_ids, _ = self.model.get_rope_index(inputs["input_ids"], inputs["image_grid_thw"], None, mask.long())
        out = self.model(input_ids=inputs["input_ids"], attention_mask=mask.long(),
                         pixel_values=inputs["pixel_values"], image_grid_thw=inputs["image_grid_thw"],
                         position_ids=position_ids, use_cache=True)
        cache = out.past_key_values
        return Prefix([layer.keys for layer in cache.layers], [layer.values for layer in cache.layers], mask,
                      position_ids.amax(dim=(0, 2)) + 1)


class StateEncoder(nn.Module):
    """The state lane's stand-in for the backbone: one token per garment keypoint (its position, plus a learned
    embedding of which keypoint it is) and one of the joint state, through a decoder of the tiny backbone's
    text structure -> the same per-layer K/V prefix the action expert attends to. With
    `cfg.instruction_token`, a first token is the mean of the instruction's byte embeddings: one checkpoint
    then tells the tasks apart by what it is told, as the image lane does, at the cost of one token."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.tokenizer = ByteTokenizer(max_length=cfg.max_text_tokens)
        self.qwen_config = tiny_qwen3vl_config(cfg, self.tokenizer)
        self.model = Qwen3VLTextModel(self.qwen_config.text_config)
        d = self.text_config.hidden_size
        self.point_in = nn.Linear(3, d)
        self.state_in = nn.Linear(cfg.state_dim, d)
        self.which = nn.Parameter(torch.randn(cfg.keypoints + 1, d) * 0.02)

    @property
    def text_config(self):
        return self.qwen_config.text_config

    def forward(self, keypoints: torch.Tensor, state: torch.Tensor, instructions: list[str]) -> Prefix:
        """Normalised keypoints (B, 3K), state (B, S) and B instructions -> the prefix of K + 1 tokens (K + 2
        with the instruction token)."""
        bsz = keypoints.shape[0]
        points = self.point_in(keypoints.reshape(bsz, self.cfg.keypoints, 3))
        tokens = torch.cat([points, self.state_in(state)[:, None]], dim=1) + self.which
        if self.cfg.instruction_token:
            ids, mask = (torch.from_numpy(a).to(tokens.device) for a in self.tokenizer.encode(instructions))
            weight = mask.float() / mask.sum(dim=1, keepdim=True).clamp_min(1)
            told = torch.einsum("bt,btd->bd", weight, self.model.embed_tokens(ids))
            tokens = torch.cat([told[:, None], tokens], dim=1)
        mask = torch.ones(bsz, tokens.shape[1], dtype=torch.bool, device=tokens.device)
        cache = self.model(inputs_embeds=tokens, attention_mask=mask.long(), use_cache=True).past_key_values
        return Prefix([layer.keys for layer in cache.layers], [layer.values for layer in cache.layers], mask,
                      torch.full((bsz,), tokens.shape[1], device=tokens.device))


def sincos(t: torch.Tensor, dim: int, max_period: float = 4.0) -> torch.Tensor:
    """(B, H) flow times in [0, 1] -> (B, H, dim) sine-cosine features (as in pi0)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period / 4e-3) * torch.arange(half, device=t.device) / half) / 4e-3
    angles = 2 * math.pi * t[..., None] * freqs
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class ActionExpert(nn.Module):
    """Decoder layers with the backbone's own structure; layer j attends to backbone layer `aligned[j]`."""

    def __init__(self, cfg: PolicyConfig, text_config) -> None:
        super().__init__()
        d = text_config.hidden_size
        self.aligned = cfg.aligned_layers(text_config.num_hidden_layers)
        self.layers = nn.ModuleList(Qwen3VLTextDecoderLayer(text_config, layer_idx=a) for a in self.aligned)
        self.norm = Qwen3VLTextRMSNorm(d, eps=text_config.rms_norm_eps)
        self.rotary = Qwen3VLTextRotaryEmbedding(text_config)
        self.state_in = nn.Linear(cfg.state_dim, d)
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.action_out = nn.Linear(d, cfg.action_dim)
        self.width, self.horizon = d, cfg.horizon

    def _attend(self, layer: Qwen3VLTextDecoderLayer, h: torch.Tensor, pk: torch.Tensor, pv: torch.Tensor,
                mask: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        attn = layer.self_attn
        bsz, n, _ = h.shape
        shape = (bsz, n, -1, attn.head_dim)
        q = attn.q_norm(attn.q_proj(h).view(shape)).transpose(1, 2)
        k = attn.k_norm(attn.k_proj(h).view(shape)).transpose(1, 2)
        v = attn.v_proj(h).view(shape).transpose(1, 2)
        q, k = apply_rotary_pos_emb(q, k, cos, sin)
        k = torch.cat([pk.to(k.dtype), k], dim=2).repeat_interleave(attn.num_key_value_groups, dim=1)
        v = torch.cat([pv.to(v.dtype), v], dim=2).repeat_interleave(attn.num_key_value_groups, dim=1)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None], scale=attn.scaling)
        return attn.o_proj(out.transpose(1, 2).reshape(bsz, n, -1))

    def context(self, prefix: Prefix, state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """What stays fixed across denoising steps: the state token, the attention mask and the rotary
        embedding of the suffix positions. Computed once per chunk by `sample_actions`."""
        bsz, n = state.shape[0], self.horizon + 1
        mask = torch.cat([prefix.mask[:, None, :].expand(bsz, n, -1),
                          torch.ones(bsz, n, n, dtype=torch.bool, device=state.device)], dim=2)
        pos = prefix.next_position[:, None] + torch.arange(n, device=state.device)[None]
        cos, sin = self.rotary(state[:, None], pos[None].expand(3, -1, -1))
        return self.state_in(state)[:, None], mask, cos, sin

    def forward(self, prefix: Prefix, state: torch.Tensor, actions: torch.Tensor, times: torch.Tensor,
                context: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """state (B, S), noisy actions (B, H, A), per-token flow times (B, H) -> velocity (B, H, A).

        Every suffix token (state, then H actions) sees the whole unpadded prefix and every suffix token.
        """
        state_token, mask, cos, sin = context if context is not None else self.context(prefix, state)
        h = torch.cat([state_token, self.action_in(actions) + self.time_mlp(sincos(times, self.width))], dim=1)
        for layer, a in zip(self.layers, self.aligned, strict=True):
            h = h + self._attend(layer, layer.input_layernorm(h), prefix.keys[a], prefix.values[a], mask, cos, sin)
            h = h + layer.mlp(layer.post_attention_layernorm(h))
        return self.action_out(self.norm(h[:, 1:]))


class VLAPolicy(nn.Module):
    """Backbone (or, in the state lane, the state encoder) + expert + the normalisation statistics saved with
    the checkpoint.

    `observation` is the lane's input: camera images (B, V, h, w, 3) uint8 for the image lane, garment
    keypoint positions (B, 3K) in metres for the state lane (normalised here, by statistics kept as buffers).
    """

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg) if cfg.lane == "image" else StateEncoder(cfg)
        self.expert = ActionExpert(cfg, self.backbone.text_config)
        if cfg.init_expert_from_backbone:
            for layer, a in zip(self.expert.layers, self.expert.aligned, strict=True):
                layer.load_state_dict(self.backbone.model.language_model.layers[a].state_dict())
        dims = {"state": cfg.state_dim, "action": cfg.action_dim} | ({"keypoints": 3 * cfg.keypoints}
                                                                    if cfg.lane == "state" else {})
        for name, dim in dims.items():
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    def set_normalisation(self, state_mean, state_std, action_mean, action_std, keypoints_mean=None,
                          keypoints_std=None) -> None:
        values = {"state_mean": state_mean, "state_std": state_std, "action_mean": action_mean,
                  "action_std": action_std}
        if self.cfg.lane == "state":
            values |= {"keypoints_mean": keypoints_mean, "keypoints_std": keypoints_std}
        for name, value in values.items():
            getattr(self, name).copy_(torch.as_tensor(value, dtype=torch.float32).clamp_min(1e-3)
                                      if name.endswith("std") else torch.as_tensor(value, dtype=torch.float32))

    def encode(self, observation: torch.Tensor, instructions: list[str], state: torch.Tensor) -> Prefix:
        """The prefix the expert attends to; `state` is normalised already."""
        if self.cfg.lane == "image":
            return self.backbone(observation, instructions)
        return self.backbone((observation.float() - self.keypoints_mean) / self.keypoints_std, state, instructions)

    def forward(self, observation: torch.Tensor, instructions: list[str], state: torch.Tensor, actions: torch.Tensor,
                times: torch.Tensor) -> torch.Tensor:
        """One velocity evaluation from scratch (backbone + expert), normalised units; what training calls.

        With k times as many rows in state/actions/times as observations (k noise draws per observation, each
        example's draws in a row), the backbone runs once per observation and its prefix is repeated k times.
        """
        draws = actions.shape[0] // observation.shape[0]
        prefix = self.encode(observation, instructions, state[::draws])
        return self.expert(prefix.repeat(draws) if draws > 1 else prefix, state, actions, times)
