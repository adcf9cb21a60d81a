"""DP3-style PointNet node encoder and the robot-state MLP."""

from __future__ import annotations

import torch
from torch import nn

from cbfocus.config import NodeConfig, PointNetConfig


class PointNetEncoder(nn.Module):
    """(..., P, C) points -> (..., out_dim): per-point MLP [Linear, (LayerNorm), ReLU]*,
    max-pool over points, Linear (+ LayerNorm)."""

    def __init__(self, cfg: PointNetConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d = cfg.in_channels
        for h in cfg.hidden_dims:
            layers.append(nn.Linear(d, h))
            if cfg.use_layernorm:
                layers.append(nn.LayerNorm(h))
            layers.append(nn.ReLU())
            d = h
        self.mlp = nn.Sequential(*layers)
        proj: list[nn.Module] = [nn.Linear(d, cfg.out_dim)]
        if cfg.final_norm == "layernorm":
            proj.append(nn.LayerNorm(cfg.out_dim))
        self.proj = nn.Sequential(*proj)
        self.out_dim = cfg.out_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = self.mlp(points)
        # max with indices: its backward scatters to the winners, cheaper than amax's mask
        x = torch.max(x, dim=-2).values
        return self.proj(x)


def mlp(dims: list[int], final_act: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or final_act:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class NodeEncoder(nn.Module):
    """Node feature = [PointNet(points), StateMLP(state)] (+ role embedding)."""

    def __init__(self, pn: PointNetConfig, node: NodeConfig, state_dim: int, num_roles: int) -> None:
        super().__init__()
        self.pointnet = PointNetEncoder(pn)
        self.state_mlp = mlp([state_dim, *node.state_mlp_dims], final_act=False)
        self.out_dim = pn.out_dim + node.state_mlp_dims[-1]
        self.role_emb = nn.Embedding(num_roles, self.out_dim) if node.role_embedding else None

    def forward(self, points: torch.Tensor, roles: torch.Tensor, state: torch.Tensor,
                node_mask: torch.Tensor | None = None) -> torch.Tensor:
        """points (B, N, P, 3), roles (B, N) long, state (B, S) -> (B, N, D). With ``node_mask``
        the PointNet runs on the present nodes only (padded slots get a zero point feature:
        the GAT gives them only their self-loop and the pooling leaves them out, so the graph
        feature is the same, at a fraction of the cost in training). An ONNX export traces
        the dense path, whose shapes do not depend on the data."""
        if node_mask is not None and not torch.onnx.is_in_onnx_export():
            present = self.pointnet(points[node_mask])
            f = present.new_zeros(*points.shape[:2], self.pointnet.out_dim).index_put((node_mask,), present)
        else:
            f = self.pointnet(points)
        s = self.state_mlp(state)[:, None, :].expand(-1, f.shape[1], -1)
        x = torch.cat([f, s], dim=-1)
        if self.role_emb is not None:
            x = x + self.role_emb(roles)
        return x
