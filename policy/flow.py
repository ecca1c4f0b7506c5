"""Flow matching with training-time real-time chunking (paper Sec. 3.3).

Convention (as in openpi/LeRobot): t = 1 is noise, t = 0 is data; x_t = t * eps + (1 - t) * a; the expert
predicts u = eps - a; t ~ Beta(1.5, 1) (scaled into [0.001, 1]); sampling runs Euler from t = 1 to 0.

RTC: the first d actions of a chunk are the committed prefix. In training they are kept clean, their
flow time is PREFIX_TIME (the data end, t = 0) and they carry no loss; at inference they are clamped to
the committed actions with the same time value, and returned exactly.
"""

from __future__ import annotations

import torch

from policy.model import VLAPolicy

PREFIX_TIME = 0.0


def token_times(t: torch.Tensor, delay: torch.Tensor, horizon: int) -> torch.Tensor:
    """(B,) chunk time and (B,) prefix lengths -> (B, H) per-token times; the prefix gets PREFIX_TIME.

    Training and inference both call this, so the prefix's time value cannot differ between them.
    """
    steps = torch.arange(horizon, device=t.device)[None]
    return torch.where(steps < delay[:, None], torch.full_like(t[:, None], PREFIX_TIME), t[:, None].expand(-1, horizon))


def sample_time(batch: int, device=None) -> torch.Tensor:
    beta = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0))
    return (beta.sample((batch,)) * 0.999 + 0.001).to(device)


def sample_delay(batch: int, max_delay: int, device=None) -> torch.Tensor:
    """d ~ uniform on 0..max_delay (d = 0 keeps plain chunk prediction in the mix)."""
    return torch.randint(0, max_delay + 1, (batch,), device=device)


def flow_loss(policy: VLAPolicy, observation: torch.Tensor, instructions: list[str], state: torch.Tensor,
              actions: torch.Tensor, valid: torch.Tensor, delay: torch.Tensor, noise: torch.Tensor | None = None,
              t: torch.Tensor | None = None, net=None, draws: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean squared velocity error over the postfix tokens that are real (not padding).

    observation: the lane's input (VLAPolicy); state (B, S) and actions (B, H, A) in physical units; valid
    (B, H) bool; delay (B,) prefix lengths. `net` runs the forward pass (default: the policy itself; the trainer passes
    its DistributedDataParallel wrapper). `draws` > 1 takes that many noise/time draws per example from one
    backbone pass (the backbone is most of a step's cost); `noise` and `t` are then (B * draws, ...), each
    example's draws in a row. Returns (loss, per-token loss (B * draws, H), zero on prefix and padding).
    """
    if draws > 1:
        state, actions, valid, delay = (x.repeat_interleave(draws, dim=0) for x in (state, actions, valid, delay))
    bsz, horizon, _ = actions.shape
    a = (actions - policy.action_mean) / policy.action_std
    s = (state - policy.state_mean) / policy.state_std
    eps = torch.randn_like(a) if noise is None else noise
    t = sample_time(bsz, device=a.device) if t is None else t
    times = token_times(t, delay, horizon)
    x = times[..., None] * eps + (1 - times[..., None]) * a
    v = (net or policy)(observation, instructions, s, x, times)
    weight = (valid & (torch.arange(horizon, device=a.device)[None] >= delay[:, None])).float()
    per_token = ((v - (eps - a)) ** 2).mean(-1) * weight
    return per_token.sum() / weight.sum().clamp_min(1.0), per_token


@torch.no_grad()
def sample_actions(policy: VLAPolicy, observation: torch.Tensor, instructions: list[str], state: torch.Tensor,
                   committed: torch.Tensor | None = None, noise: torch.Tensor | None = None,
                   draws: int = 1) -> torch.Tensor:
    """An action chunk (B, H, A) in physical units; its first d = committed.shape[1] actions are `committed`.
    With `draws` > 1, that many chunks per observation from one backbone pass: (B * draws, H, A), each
    observation's draws in a row (`noise`, if given, has as many rows)."""
    cfg = policy.cfg
    horizon = cfg.horizon
    d = 0 if committed is None else committed.shape[1]
    if d >= horizon:
        raise ValueError(f"a committed prefix of {d} actions leaves nothing to predict (horizon {horizon})")
    s = (state - policy.state_mean) / policy.state_std
    prefix = policy.encode(observation, instructions, s)
    if draws > 1:
        prefix, s = prefix.repeat(draws), s.repeat_interleave(draws, dim=0)
        committed = None if committed is None else committed.repeat_interleave(draws, dim=0)
    bsz = s.shape[0]
    x = torch.randn(bsz, horizon, cfg.action_dim, device=state.device) if noise is None else noise.clone()
    delay = torch.full((bsz,), d, device=state.device)
    if d:
        x[:, :d] = (committed - policy.action_mean) / policy.action_std
    context = policy.expert.context(prefix, s)  # one backbone pass and one context for all steps
    steps = cfg.denoise_steps
    for k in range(steps):
        t = torch.full((bsz,), 1.0 - k / steps, device=state.device)
        v = policy.expert(prefix, s, x, token_times(t, delay, horizon), context)
        x[:, d:] = x[:, d:] - v[:, d:] / steps
    out = x * policy.action_std + policy.action_mean
    if d:
        out[:, :d] = committed
    return out
