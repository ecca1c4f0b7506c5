"""The flow-matching VLA on a real tiny Qwen3-VL built in code: layer alignment, RTC, overfitting, checkpoints."""

from dataclasses import replace

import pytest
import torch

from policy import PREFIX_TIME, PolicyConfig, PolicyConfigError, VLAPolicy, flow_loss, get_preset, sample_actions
from policy.checkpoint import load_checkpoint, save_checkpoint

B, H, A = 2, 50, 14


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return VLAPolicy(PolicyConfig())


@pytest.fixture(scope="module")
def batch():
    g = torch.Generator().manual_seed(1)
    images = torch.randint(0, 256, (B, 3, 48, 64, 3), dtype=torch.uint8, generator=g)
    return {"observation": images, "instructions": ["fold the towel in half", "fold it"],
            "state": torch.randn(B, A, generator=g), "actions": torch.randn(B, H, A, generator=g),
            "valid": torch.ones(B, H, dtype=torch.bool)}


def velocity(policy, batch, prefix=None):
    prefix = prefix or policy.backbone(batch["observation"], batch["instructions"])
    x = torch.randn(B, H, A, generator=torch.Generator().manual_seed(2))
    return policy.expert(prefix, batch["state"], x, torch.full((B, H), 0.5)), prefix


def test_pruned_expert_keeps_every_other_layer_and_attends_to_its_aligned_layer(policy, batch):
    layers = policy.backbone.text_config.num_hidden_layers
    assert len(policy.expert.layers) == layers // 2 and policy.expert.aligned == [0, 2]
    assert [layer.self_attn.layer_idx for layer in policy.expert.layers] == [0, 2]
    with torch.no_grad():
        base, prefix = velocity(policy, batch)
        for a in range(layers):
            keys = [k.clone() for k in prefix.keys]
            keys[a] = keys[a] + torch.randn_like(keys[a])
            changed = prefix.__class__(keys, prefix.values, prefix.mask, prefix.next_position)
            out, _ = velocity(policy, batch, changed)
            # Only the K/V of an aligned (retained) layer reach the expert.
            assert (not torch.allclose(out, base)) == (a in policy.expert.aligned), a


def test_full_expert_has_every_layer(batch):
    full = VLAPolicy(PolicyConfig(expert="full"))
    assert full.expert.aligned == [0, 1, 2, 3]
    params = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    pruned = VLAPolicy(PolicyConfig())
    assert params(pruned.expert.layers) * 2 == params(full.expert.layers)


def test_committed_prefix_carries_no_loss_and_its_targets_do_not_matter(policy, batch):
    delay = torch.tensor([7, 0])
    noise = torch.randn(B, H, A, generator=torch.Generator().manual_seed(3))
    t = torch.tensor([0.6, 0.3])
    loss, per_token = flow_loss(policy, **batch, delay=delay, noise=noise, t=t)
    assert torch.all(per_token[0, :7] == 0) and torch.all(per_token[0, 7:] > 0)
    # A different noise draw on the prefix changes only the prefix's (ignored) targets: same loss, exactly.
    other = noise.clone()
    other[0, :7] = torch.randn(7, A)
    loss2, per2 = flow_loss(policy, **batch, delay=delay, noise=other, t=t)
    assert torch.equal(loss, loss2) and torch.equal(per_token, per2)


def test_several_noise_draws_share_one_backbone_pass_and_equal_the_repeated_batch(policy, batch):
    k, delay = 3, torch.tensor([5, 0])
    g = torch.Generator().manual_seed(6)
    noise, t = torch.randn(B * k, H, A, generator=g), torch.rand(B * k, generator=g)
    calls = []
    hook = policy.backbone.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    try:
        loss, per_token = flow_loss(policy, **batch, delay=delay, noise=noise, t=t, draws=k)
    finally:
        hook.remove()
    assert calls == [B] and per_token.shape == (B * k, H)
    # The same draws with every example copied k times in a row (k backbone passes' worth of work).
    repeated = {key: (v.repeat_interleave(k, 0) if torch.is_tensor(v) else [x for x in v for _ in range(k)])
                for key, v in batch.items()}
    expected, per_expected = flow_loss(policy, **repeated, delay=delay.repeat_interleave(k), noise=noise, t=t)
    assert torch.allclose(loss, expected, atol=1e-6) and torch.allclose(per_token, per_expected, atol=1e-6)


def test_inference_returns_the_committed_prefix_exactly(policy, batch):
    committed = batch["actions"][:, :9] * 3.7 + 0.1
    out = sample_actions(policy.eval(), batch["observation"], batch["instructions"], batch["state"],
                         committed=committed)
    assert out.shape == (B, H, A)
    assert torch.equal(out[:, :9], committed)
    assert torch.isfinite(out).all()


def test_several_draws_at_inference_share_one_backbone_pass_and_each_keeps_the_prefix(policy, batch):
    k, committed = 3, batch["actions"][:, :5]
    noise = torch.randn(B * k, H, A, generator=torch.Generator().manual_seed(7))
    calls = []
    hook = policy.backbone.register_forward_hook(lambda m, args, out: calls.append(len(args[0])))
    try:
        many = sample_actions(policy.eval(), batch["observation"], batch["instructions"], batch["state"],
                              committed=committed, noise=noise, draws=k)
    finally:
        hook.remove()
    assert calls == [B] and many.shape == (B * k, H, A)
    assert torch.equal(many[:, :5], committed.repeat_interleave(k, 0))
    for i in range(B):  # each draw is what one draw alone with that noise gives
        for j in range(k):
            alone = sample_actions(policy, batch["observation"][i:i + 1], batch["instructions"][i:i + 1],
                                   batch["state"][i:i + 1], committed=committed[i:i + 1],
                                   noise=noise[i * k + j:i * k + j + 1])
            assert torch.allclose(many[i * k + j], alone[0], atol=1e-5)
    assert not torch.allclose(many[0, 5:], many[1, 5:])  # the draws differ after the prefix


def test_prefix_time_is_the_same_in_training_and_inference(policy, batch):
    seen = []
    hook = policy.expert.register_forward_pre_hook(lambda m, args: seen.append(args[3].detach().clone()))
    try:
        flow_loss(policy, **batch, delay=torch.tensor([6, 6]))
        train_times = seen[-1]
        seen.clear()
        sample_actions(policy, batch["observation"], batch["instructions"], batch["state"],
                       committed=batch["actions"][:, :6])
    finally:
        hook.remove()
    assert len(seen) == policy.cfg.denoise_steps
    assert torch.all(train_times[:, :6] == PREFIX_TIME)
    for times in seen:
        assert torch.all(times[:, :6] == PREFIX_TIME)  # the same value at every denoising step
        assert torch.all(times[:, 6:] > PREFIX_TIME)


def test_a_tiny_batch_overfits(batch):
    torch.manual_seed(0)
    policy = VLAPolicy(replace(PolicyConfig(), horizon=8, rtc_max_delay=3))
    data = {**batch, "actions": batch["actions"][:, :8], "valid": batch["valid"][:, :8]}
    noise = torch.randn(B, 8, A, generator=torch.Generator().manual_seed(4))
    t, delay = torch.tensor([0.7, 0.4]), torch.tensor([2, 0])
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    first = None
    for _ in range(150):
        loss, _ = flow_loss(policy, **data, delay=delay, noise=noise, t=t)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first or loss.item()
    assert loss.item() < first / 10, (first, loss.item())


def test_save_then_load_gives_identical_actions(policy, batch, tmp_path):
    policy.set_normalisation(torch.zeros(A), torch.full((A,), 2.0), torch.ones(A), torch.full((A,), 0.5))
    save_checkpoint(policy, tmp_path / "ckpt", lineage={"rounds": []})
    loaded = load_checkpoint(tmp_path / "ckpt")
    noise = torch.randn(B, H, A, generator=torch.Generator().manual_seed(5))
    args = (batch["observation"], batch["instructions"], batch["state"])
    a = sample_actions(policy.eval(), *args, noise=noise)
    b = sample_actions(loaded, *args, noise=noise)
    assert torch.equal(a, b)
    assert torch.equal(loaded.action_std, torch.full((A,), 0.5))


def test_presets_and_bad_config():
    assert get_preset("tiny").expert == "pruned"
    with pytest.raises(PolicyConfigError, match="Did you mean 'tiny'"):
        get_preset("tiyn")
    with pytest.raises(PolicyConfigError, match="rtc_max_delay"):
        PolicyConfig(horizon=10, rtc_max_delay=10)


def test_real_weight_preset_without_its_folder_says_where_to_put_it():
    with pytest.raises(PolicyConfigError, match="no Qwen3-VL weights at models/Qwen3-VL-2B-Instruct"):
        VLAPolicy(get_preset("qwen3vl-2b"))
