import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cbfocus.config import NodeConfig, PointNetConfig, UNetConfig, preset
from cbfocus.models.pointnet import NodeEncoder, PointNetEncoder
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.models.unet import ConditionalUnet1D


def test_pointnet_shapes_layernorm_and_order_invariance():
    on = PointNetEncoder(PointNetConfig())
    off = PointNetEncoder(PointNetConfig(use_layernorm=False, final_norm="none"))
    assert any(isinstance(m, torch.nn.LayerNorm) for m in on.modules())
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in off.modules())
    # paper structure: 3 -> 64 -> 128 -> 256, max-pool, -> 64
    lin = [m for m in off.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in lin] == [(3, 64), (64, 128), (128, 256), (256, 64)]
    p = torch.randn(2, 5, 100, 3)
    f = on(p)
    assert f.shape == (2, 5, 64)
    assert (on(p[:, :, torch.randperm(100)]) - f).abs().max() < 1e-5


def test_node_encoder_dims():
    enc = NodeEncoder(PointNetConfig(), NodeConfig(), state_dim=9, num_roles=5)
    out = enc(torch.randn(2, 3, 100, 3), torch.zeros(2, 3, dtype=torch.long), torch.randn(2, 9))
    assert out.shape == (2, 3, 128)


def test_unet_precomputed_conditioning_matches_forward():
    torch.manual_seed(0)
    for cfg in (UNetConfig(down_dims=(32, 64, 128)), UNetConfig(down_dims=(16, 32), cond_predict_scale=False)):
        net = ConditionalUnet1D(8, 40, cfg).eval()
        x, t, g = torch.randn(3, 16, 8), torch.tensor([0, 5, 99]), torch.randn(3, 40)
        out = net(x, t, g)
        assert out.shape == x.shape
        cache = net.project_global(g)
        assert cache.shape == (3, net.cache_dim)
        assert (net.denoise(x, t, cache) - out).abs().max() < 1e-5
        # conditioning matters
        assert (net(x, t, g + 1) - out).abs().max() > 1e-4
        # the split FiLM (global part + step part) is the paper's Linear(Mish([step_emb, cond]))
        with torch.no_grad():
            whole = torch.cat([b.cond(F.mish(torch.cat([net.step_encoder(t), g], -1))) for b in net.blocks], -1)
            assert (cache + net.step_film(t) - whole).abs().max() < 1e-5
        # and every block, called as an ordinary module, gets its own part of it
        got = {}
        hooks = [b.register_forward_hook(lambda m, args, out, got=got: got.__setitem__(m, args[1])) for b in net.blocks]
        with torch.no_grad():
            net(x, t, g)
            for b in net.blocks:
                assert (got[b] - b.cond(F.mish(torch.cat([net.step_encoder(t), g], -1)))).abs().max() < 1e-5
        for h in hooks:
            h.remove()
        assert len(got) == len(net.blocks)


def test_module_apply_initializes_the_whole_policy_net():
    torch.manual_seed(0)
    cfg = preset("tiny")
    net = FocusPolicyNet(cfg)
    layers = (nn.Linear, nn.Conv1d, nn.ConvTranspose1d)
    init_names = {f"{n}.{p}" for n, m in net.named_modules() if isinstance(m, layers) for p in ("weight", "bias")}
    assert any(".cond." in n for n in init_names)  # the U-Net blocks' FiLM projections are among them
    before = {k: v.clone() for k, v in net.state_dict().items()}
    seen = []

    def init(m):
        seen.append(m)
        if isinstance(m, layers):
            nn.init.constant_(m.weight, 0.01)
            if m.bias is not None:
                nn.init.zeros_(m.bias)

    assert net.apply(init) is net
    assert set(seen) == set(net.modules())
    for k, v in net.state_dict().items():
        if k in init_names:
            assert torch.all(v == (0.01 if k.endswith("weight") else 0.0)), k
            assert not torch.equal(v, before[k]), k
        else:
            assert torch.equal(v, before[k]), k
    x = torch.randn(2, cfg.horizon, cfg.action_dim)
    assert torch.isfinite(net.unet(x, torch.tensor([0, 99]), torch.randn(2, cfg.global_cond_dim))).all()


def test_a_low_rank_film_is_the_product_of_its_factors():
    """With ``cond_rank`` every block's FiLM reads the condition through one shared linear map: the
    network computes Linear_b(cond_down(Mish(cond))), the blocks hold far fewer weights, and the
    folded weights of ``global_columns`` give the same conditioning."""
    torch.manual_seed(0)
    full = ConditionalUnet1D(8, 400, UNetConfig(down_dims=(32, 64, 128)))
    low = ConditionalUnet1D(8, 400, UNetConfig(down_dims=(32, 64, 128), cond_rank=24)).eval()
    on_cond = lambda u: sum(b.cond.weight[:, b.step_dim:].numel() for b in u.blocks)  # noqa: E731
    assert on_cond(low) + low.cond_down.weight.numel() < on_cond(full) / 4
    assert all(b.cond.in_features == low.blocks[0].step_dim + 24 for b in low.blocks)
    x, t, g = torch.randn(3, 16, 8), torch.tensor([0, 5, 99]), torch.randn(3, 400)
    with torch.no_grad():
        cache = low.project_global(g)
        h = low.cond_down(F.mish(g))
        want = torch.cat([b.project_global(h) for b in low.blocks], -1)
        torch.testing.assert_close(cache, want)
        folded = F.linear(F.mish(g), low.global_columns([(0, 150), (150, 400)]), low.global_bias())
        torch.testing.assert_close(folded, cache, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(low.denoise(x, t, cache), low(x, t, g))
        assert (low(x, t, g + 1) - low(x, t, g)).abs().max() > 1e-4


@pytest.mark.parametrize("name", ["tiny", "cpu", "cpu-low-rank"])
def test_text_part_plus_observation_part_is_the_whole_conditioning(name):
    torch.manual_seed(0)
    cfg = preset(name.removesuffix("-low-rank"))
    if name.endswith("-low-rank"):
        cfg = cfg.model_copy(update={"unet": cfg.unet.model_copy(update={"cond_rank": 256,
                                                                          "diffusion_step_embed_dim": 64})})
    net = FocusPolicyNet(cfg).eval()
    g, s = torch.randn(3, cfg.n_obs_steps, cfg.gat.out_dim), torch.randn(3, cfg.n_obs_steps, cfg.state_dim)
    t = torch.randn(3, cfg.text.embed_dim)
    with torch.no_grad():
        whole = net.unet.project_global(net.global_cond(g, s, t))
        split = net.obs_cond_cache(g, s, net.text_part(t))
        assert (split - whole).abs().max() < 1e-5 * max(1.0, whole.abs().max().item())
        # each part really depends on its inputs
        assert (net.obs_cond_cache(g + 1, s, net.text_part(t)) - whole).abs().max() > 1e-4
        assert (net.obs_cond_cache(g, s, net.text_part(t + 1)) - whole).abs().max() > 1e-4


def test_cpu_preset_predicts_the_clean_chunk_in_one_step():
    cfg = preset("cpu")
    assert (cfg.diffusion.prediction_type, cfg.diffusion.sampler, cfg.diffusion.num_inference_steps) == ("sample", "ddim", 1)
    assert cfg.unet.down_dims == (64, 128, 256)


def test_paper_preset_dims():
    cfg = preset("paper")
    assert cfg.unet.down_dims == (256, 512, 1024) and cfg.unet.kernel_size == 5 and cfg.unet.n_groups == 8
    assert cfg.diffusion.sampler == "ddpm" and cfg.diffusion.num_inference_steps == 100
    assert cfg.diffusion.prediction_type == "epsilon"
    assert cfg.diffusion.beta_schedule == "squaredcos_cap_v2"
    assert cfg.node_dim == 128 and cfg.gat.heads == 4 and cfg.gat.out_dim == 512
    assert cfg.global_cond_dim == (512 + 9 + 512) * 2
    assert (cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps, cfg.action_dim) == (16, 2, 8, 8)
