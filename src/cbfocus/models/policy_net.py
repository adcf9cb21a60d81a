"""The whole network: node encoder -> GAT -> graph feature; text projection; U-Net."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cbfocus.config import PolicyConfig
from cbfocus.graph.scene_graph import ROLES
from cbfocus.graph.tensors import NUM_RELATIONS
from cbfocus.models.gat import GraphAttentionEncoder, SlotConcatEncoder
from cbfocus.models.pointnet import NodeEncoder, mlp
from cbfocus.models.unet import ConditionalUnet1D


class FocusPolicyNet(nn.Module):
    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.node_encoder = NodeEncoder(cfg.pointnet, cfg.node, cfg.state_dim, len(ROLES))
        # the graph encoder: the GAT, or the slot concatenation of the "no GNN" ablation
        self.gat = (GraphAttentionEncoder(self.node_encoder.out_dim, cfg.gat, NUM_RELATIONS) if cfg.gat.encoder == "gat"
                    else SlotConcatEncoder(self.node_encoder.out_dim, cfg.gat))
        self.text_proj = mlp([cfg.text.embed_dim, *cfg.text.proj_dims], final_act=False)
        self.unet = ConditionalUnet1D(cfg.action_dim, cfg.global_cond_dim, cfg.unet)

    def encode_graph(self, points: torch.Tensor, node_mask: torch.Tensor, roles: torch.Tensor,
                     edges: torch.Tensor, state: torch.Tensor, skip_padding: bool = True) -> torch.Tensor:
        """Batched graphs (B, N, ...) and normalized robot state (B, S) -> (B, gat.out_dim).
        ``skip_padding``: run the PointNet on present nodes only (same result, less work)."""
        x = self.node_encoder(points, roles, state, node_mask if skip_padding else None)
        return self.gat(x, edges, node_mask)

    def forward(self, points: torch.Tensor, node_mask: torch.Tensor, roles: torch.Tensor, edges: torch.Tensor,
                state: torch.Tensor, text_emb: torch.Tensor, noisy_action: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """The training pass: observation histories (B, To, N, ...), normalized states (B, To, S),
        text embeddings (B, Dt), noisy chunks (B, H, A) at ``timesteps`` (B,) -> the U-Net's
        prediction (B, H, A)."""
        B, To = points.shape[:2]
        flat = lambda x: x.flatten(0, 1)  # noqa: E731
        feat = self.encode_graph(flat(points), flat(node_mask), flat(roles), flat(edges), flat(state)).view(B, To, -1)
        return self.denoise(feat, state, text_emb, noisy_action, timesteps)

    def denoise(self, graph_feat: torch.Tensor, state: torch.Tensor, text_emb: torch.Tensor,
                noisy_action: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """The pass after the graph encoder: graph features (B, To, G) of the histories, as
        :meth:`encode_graph` gives them, instead of the graphs; otherwise :meth:`forward`."""
        return self.unet(noisy_action, timesteps, self.global_cond(graph_feat, state, text_emb))

    def global_cond(self, graph_feat: torch.Tensor, state: torch.Tensor, text_emb: torch.Tensor) -> torch.Tensor:
        """graph_feat (B, To, G), normalized state (B, To, S), text_emb (B, Dt) -> (B, To*(G+S+T))."""
        t = self.text_proj(text_emb)[:, None, :].expand(-1, graph_feat.shape[1], -1)
        return torch.cat([graph_feat, state, t], dim=-1).flatten(1)

    @property
    def encoder_modules(self) -> tuple[nn.Module, ...]:
        """The graph encoder: what turns one focused graph and robot state into its feature."""
        return self.node_encoder, self.gat

    # Everything constant across denoising steps, projected for the U-Net's FiLM layers
    # (``unet.project_global(global_cond(...))``), in two parts: the text's share is constant for
    # a sub-goal and is computed once per text (``text_part``); each action chunk then projects
    # only the observations (``obs_cond_cache``).
    def cond_weights(self) -> dict[str, torch.Tensor]:
        """The FiLM projection split by input: ``obs`` (cache_dim, To*(G+S)) on the flattened
        graph features and states, ``text`` (cache_dim, T) on the projected text (its columns
        summed over the frames, which all hold the same text) and the ``bias``. Backends
        compute these once; in an ONNX export they become constants."""
        c = self.cfg
        obs, txt = c.gat.out_dim + c.state_dim, c.text.proj_dims[-1]
        frames = [i * (obs + txt) for i in range(c.n_obs_steps)]
        text = self.unet.global_columns([(f + obs, f + obs + txt) for f in frames])
        return {"obs": self.unet.global_columns([(f, f + obs) for f in frames]),
                "text": text.view(len(text), c.n_obs_steps, txt).sum(1), "bias": self.unet.global_bias()}

    def text_part(self, text_emb: torch.Tensor, weights: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """(B, Dt) -> (B, cache_dim): the text's share of the FiLM conditioning, bias included."""
        w = weights or self.cond_weights()
        return F.linear(F.mish(self.text_proj(text_emb)), w["text"], w["bias"])

    def obs_cond_cache(self, graph_feat: torch.Tensor, state: torch.Tensor, text_part: torch.Tensor,
                       weights: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """The FiLM conditioning from the observations and a precomputed :meth:`text_part`."""
        w = weights or self.cond_weights()
        obs = torch.cat([graph_feat, state], dim=-1).flatten(1)
        return F.linear(F.mish(obs), w["obs"]) + text_part


def check_history_growth(frm: PolicyConfig, to: PolicyConfig) -> None:
    """Raise ValueError unless a policy of ``frm`` can grow into one of ``to`` (:func:`longer_history`):
    the same or a longer history at the same spacing."""
    if to.n_obs_steps < frm.n_obs_steps or to.obs_stride != frm.obs_stride:
        raise ValueError(f"a history of {frm.n_obs_steps} frames {frm.obs_stride} steps apart grows only into a "
                         f"longer one at the same spacing, not {to.n_obs_steps} frames {to.obs_stride} steps apart")


def longer_history(state_dict: dict[str, torch.Tensor], frm: PolicyConfig, to: PolicyConfig) -> dict[str, torch.Tensor]:
    """The weights of a policy trained with ``frm.n_obs_steps`` frames of history, for a network
    of ``to`` that sees more frames at the same spacing. The global condition holds one block per
    frame, oldest first; each U-Net block's FiLM weight keeps its columns for the frames both
    histories share (the newest) and gets zero columns for the older ones, so the network starts
    out computing what the shorter one did for the same newest frames and learns what the older
    frames add from there. (The chunk still starts ``n_obs_steps - 1`` steps before the current
    frame, so the targets shift by the added frames' count of steps.)"""
    check_history_growth(frm, to)
    new_cols = (to.n_obs_steps - frm.n_obs_steps) * frm.obs_feature_dim
    out = dict(state_dict)
    if frm.unet.cond_rank:   # the blocks read the shared low-rank factor: it alone reads the condition
        w = state_dict["unet.cond_down.weight"]
        assert w.shape == (frm.unet.cond_rank, frm.global_cond_dim), w.shape
        out["unet.cond_down.weight"] = torch.cat([w.new_zeros(w.shape[0], new_cols), w], dim=1)
        return out
    step_dim = frm.unet.diffusion_step_embed_dim
    for k, w in state_dict.items():
        if k.startswith("unet.") and k.endswith(".cond.weight"):
            assert w.shape[1] == step_dim + frm.global_cond_dim, k
            out[k] = torch.cat([w[:, :step_dim], w.new_zeros(w.shape[0], new_cols), w[:, step_dim:]], dim=1)
    return out


class Denoiser(nn.Module):
    """The trainable part of a :class:`FocusPolicyNet` whose graph encoder is frozen (its text
    projection and U-Net, sharing the net's parameters); ``forward`` is the net's
    :meth:`~FocusPolicyNet.denoise`, so that DistributedDataParallel can wrap it."""

    def __init__(self, net: FocusPolicyNet) -> None:
        super().__init__()
        self.text_proj, self.unet = net.text_proj, net.unet
        self._net = (net,)   # a tuple: not registered, so the encoder's parameters stay out

    def forward(self, graph_feat, state, text_emb, noisy_action, timesteps) -> torch.Tensor:
        return self._net[0].denoise(graph_feat, state, text_emb, noisy_action, timesteps)
