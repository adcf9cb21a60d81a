import pytest
import torch

from cbfocus.config import preset
from cbfocus.graph.tensors import NUM_RELATIONS
from cbfocus.models.policy_net import FocusPolicyNet, longer_history


def _inputs(cfg, frames: int, gen: torch.Generator):
    B, N, P = 3, cfg.gat.max_nodes, cfg.points_per_node
    points = torch.randn(B, frames, N, P, 3, generator=gen)
    mask = torch.zeros(B, frames, N, dtype=torch.bool)
    mask[..., :3] = True
    roles = torch.randint(0, 3, (B, frames, N), generator=gen)
    edges = torch.randint(0, 2, (B, frames, N, N, NUM_RELATIONS), generator=gen).float()
    state = torch.randn(B, frames, cfg.state_dim, generator=gen)
    text = torch.randn(B, cfg.text.embed_dim, generator=gen)
    noisy = torch.randn(B, cfg.horizon, cfg.action_dim, generator=gen)
    return points, mask, roles, edges, state, text, noisy, torch.tensor([0, 40, 99])


def _low_rank(cfg, rank: int):
    return cfg.model_copy(update={"unet": cfg.unet.model_copy(update={"cond_rank": rank})})


@pytest.mark.parametrize("rank", [None, 16])
def test_a_longer_history_starts_from_the_shorter_ones_prediction(rank):
    """A 2-frame policy's weights, grown to 3 frames, predict for any oldest frame what the
    2-frame policy predicts from the two newest; the oldest frame's columns then learn (in the
    blocks' FiLM weights, or with a low-rank FiLM in the shared factor's)."""
    short_cfg = _low_rank(preset("tiny", state_dim=4, action_dim=4), rank)
    long_cfg = _low_rank(preset("tiny", state_dim=4, action_dim=4, n_obs_steps=3), rank)
    torch.manual_seed(0)
    short = FocusPolicyNet(short_cfg).eval()
    for p in short.parameters():   # no zero columns to begin with
        torch.nn.init.normal_(p, std=0.1)
    grown = FocusPolicyNet(long_cfg).eval()
    grown.load_state_dict(longer_history(short.state_dict(), short_cfg, long_cfg))
    gen = torch.Generator().manual_seed(1)
    points, mask, roles, edges, state, text, noisy, t = _inputs(long_cfg, 3, gen)
    with torch.no_grad():
        want = short(points[:, 1:], mask[:, 1:], roles[:, 1:], edges[:, 1:], state[:, 1:], text, noisy, t)
        got = grown(points, mask, roles, edges, state, text, noisy, t)
        other = points.clone()
        other[:, 0] += 1.0   # another oldest frame changes nothing yet
        again = grown(other, mask, roles, edges, state, text, noisy, t)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(again, want, rtol=1e-5, atol=1e-5)
    loss = grown(points, mask, roles, edges, state, text, noisy, t).square().mean()
    loss.backward()
    if rank:
        w, step = grown.unet.cond_down.weight.grad, 0
    else:
        w, step = grown.unet.blocks[0].cond.weight.grad, long_cfg.unet.diffusion_step_embed_dim
    assert w[:, step: step + long_cfg.obs_feature_dim].abs().sum() > 0   # the oldest frame's columns learn


def test_a_history_only_grows_at_its_own_spacing():
    two = preset("tiny", state_dim=4, action_dim=4)
    sd = FocusPolicyNet(two).state_dict()
    with pytest.raises(ValueError, match="longer one at the same spacing"):
        longer_history(sd, preset("tiny", state_dim=4, action_dim=4, n_obs_steps=3), two)
    with pytest.raises(ValueError, match="4 steps apart"):
        longer_history(sd, two, preset("tiny", state_dim=4, action_dim=4, n_obs_steps=3, obs_stride=4))
