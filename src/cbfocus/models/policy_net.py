"""The whole network: node encoder -> GAT -> graph feature; text projection; U-Net."""

from __future__ import annotations

import torch
from torch import nn

from cbfocus.config import PolicyConfig
from cbfocus.graph.scene_graph import ROLES
from cbfocus.graph.tensors import NUM_RELATIONS
from cbfocus.models.gat import GraphAttentionEncoder
from cbfocus.models.pointnet import NodeEncoder, mlp
from cbfocus.models.unet import ConditionalUnet1D


class FocusPolicyNet(nn.Module):
    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.node_encoder = NodeEncoder(cfg.pointnet, cfg.node, cfg.state_dim, len(ROLES))
        self.gat = GraphAttentionEncoder(self.node_encoder.out_dim, cfg.gat, NUM_RELATIONS)
        self.text_proj = mlp([cfg.text.embed_dim, *cfg.text.proj_dims], final_act=False)
        self.unet = ConditionalUnet1D(cfg.action_dim, cfg.global_cond_dim, cfg.unet)

    def encode_graph(self, points: torch.Tensor, node_mask: torch.Tensor, roles: torch.Tensor,
                     edges: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Batched graphs (B, N, ...) and normalized robot state (B, S) -> (B, gat.out_dim)."""
        x = self.node_encoder(points, roles, state)
        return self.gat(x, edges, node_mask)

    def global_cond(self, graph_feat: torch.Tensor, state: torch.Tensor, text_emb: torch.Tensor) -> torch.Tensor:
        """graph_feat (B, To, G), normalized state (B, To, S), text_emb (B, Dt) -> (B, To*(G+S+T))."""
        t = self.text_proj(text_emb)[:, None, :].expand(-1, graph_feat.shape[1], -1)
        return torch.cat([graph_feat, state, t], dim=-1).flatten(1)

    def cond_cache(self, graph_feat: torch.Tensor, state: torch.Tensor, text_emb: torch.Tensor) -> torch.Tensor:
        """Everything constant across denoising steps, projected for the U-Net's FiLM layers."""
        return self.unet.project_global(self.global_cond(graph_feat, state, text_emb))
