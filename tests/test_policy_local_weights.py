"""Real-scale presets load weights, processor and tokenizer from a local folder (no hub). Checked on a tiny
Qwen3-VL saved with `save_pretrained`, with a processor built in code, as a real checkpoint folder looks."""

import numpy as np
import pytest
import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers
from transformers import Qwen2TokenizerFast, Qwen3VLConfig, Qwen3VLModel, Qwen3VLProcessor
from transformers.models.qwen2_vl.image_processing_qwen2_vl_fast import Qwen2VLImageProcessorFast
from transformers.models.qwen3_vl.video_processing_qwen3_vl import Qwen3VLVideoProcessor

from policy import BackboneConfig, PolicyConfig, VLAPolicy, sample_actions

SPECIALS = ["<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = tmp_path_factory.mktemp("qwen3vl-local")
    vocab = {chr(i): i - 32 for i in range(32, 127)}
    tok = Tokenizer(models.WordLevel(vocab={**vocab, "[UNK]": len(vocab)}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Split(pattern="", behavior="isolated")
    tok.decoder = decoders.Fuse()
    fast = Qwen2TokenizerFast(tokenizer_object=tok, unk_token="[UNK]", pad_token="[UNK]")
    fast.add_special_tokens({"additional_special_tokens": SPECIALS})
    image = Qwen2VLImageProcessorFast(patch_size=16, merge_size=2, temporal_patch_size=2, min_pixels=64 * 96,
                                      max_pixels=64 * 96)
    video = Qwen3VLVideoProcessor(patch_size=16, merge_size=2, temporal_patch_size=2)
    Qwen3VLProcessor(image_processor=image, tokenizer=fast, video_processor=video).save_pretrained(path)
    ids = {t: fast.convert_tokens_to_ids(t) for t in SPECIALS}
    config = Qwen3VLConfig(
        text_config=dict(vocab_size=len(fast), hidden_size=64, intermediate_size=128, num_hidden_layers=4,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16, max_position_embeddings=4096,
                         rope_scaling={"rope_type": "default", "mrope_section": [4, 2, 2], "mrope_interleaved": True}),
        vision_config=dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=16,
                           spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=64, num_position_embeddings=16,
                           deepstack_visual_indexes=[0]),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"])
    torch.manual_seed(0)
    Qwen3VLModel(config).save_pretrained(path)
    return path


def test_local_weights_load_and_the_expert_starts_from_the_aligned_layers(folder):
    policy = VLAPolicy(PolicyConfig(name="local", backbone=BackboneConfig(path=str(folder)),
                                    init_expert_from_backbone=True))
    saved = Qwen3VLModel.from_pretrained(folder, local_files_only=True)
    assert torch.equal(policy.backbone.model.language_model.layers[2].mlp.up_proj.weight,
                       saved.language_model.layers[2].mlp.up_proj.weight)
    for layer, a in zip(policy.expert.layers, policy.expert.aligned, strict=True):
        assert torch.equal(layer.self_attn.q_proj.weight, saved.language_model.layers[a].self_attn.q_proj.weight)
    images = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (1, 3, 240, 320, 3), dtype=np.uint8))
    committed = torch.zeros(1, 4, 14)
    out = sample_actions(policy.eval(), images, ["fold the towel in half"], torch.zeros(1, 14), committed=committed)
    assert out.shape == (1, 50, 14) and torch.isfinite(out).all() and torch.equal(out[:, :4], committed)
