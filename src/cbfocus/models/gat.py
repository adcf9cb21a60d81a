"""Dense masked GAT with typed edges, batched and ONNX-exportable.

:class:`DenseGATConv` computes what PyG's ``GATConv(in, out, heads, concat, edge_dim=...,
add_self_loops=False)`` computes on the same edge list (the test suite checks it against
PyG to 1e-5), but on padded dense batches ``(B, N, ...)``: one call serves a whole batch,
and the exported ONNX graph takes any batch size and node count.

Edge attributes are relation-type embeddings: a multi-hot over edge types times a learned
table, so an edge that holds several relations carries the sum of their embeddings.
Self-loops carry their own type, and with ``context_edges`` every other node pair gets the
type ``none``: message passing reaches every node, and the relations steer the attention.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cbfocus.config import GATConfig
from cbfocus.relations.vocab import NUM_EDGE_TYPES, NONE_EDGE, SELF_EDGE

NEG = -1e9


class DenseGATConv(nn.Module):
    """Parameter names follow PyG's GATConv (lin, att_src, att_dst, lin_edge, att_edge, bias)."""

    def __init__(self, in_dim: int, out_dim: int, heads: int, concat: bool, edge_dim: int,
                 negative_slope: float = 0.2) -> None:
        super().__init__()
        self.heads, self.out_dim, self.concat, self.negative_slope = heads, out_dim, concat, negative_slope
        self.lin = nn.Linear(in_dim, heads * out_dim, bias=False)
        self.att_src = nn.Parameter(torch.empty(1, heads, out_dim))
        self.att_dst = nn.Parameter(torch.empty(1, heads, out_dim))
        self.lin_edge = nn.Linear(edge_dim, heads * out_dim, bias=False)
        self.att_edge = nn.Parameter(torch.empty(1, heads, out_dim))
        self.bias = nn.Parameter(torch.zeros(heads * out_dim if concat else out_dim))
        for p in (self.att_src, self.att_dst, self.att_edge):
            nn.init.xavier_uniform_(p)
        nn.init.xavier_uniform_(self.lin.weight)
        nn.init.xavier_uniform_(self.lin_edge.weight)

    def forward(self, x: torch.Tensor, edge_attr: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        """x (B, N, F); edge_attr (B, N_dst, N_src, E); adj (B, N_dst, N_src) bool."""
        B, N, _ = x.shape
        H, C = self.heads, self.out_dim
        xw = self.lin(x).view(B, N, H, C)
        a_src = (xw * self.att_src).sum(-1)            # (B, N, H)
        a_dst = (xw * self.att_dst).sum(-1)
        e = self.lin_edge(edge_attr).view(B, N, N, H, C)
        a_edge = (e * self.att_edge).sum(-1)           # (B, Nd, Ns, H)
        logits = a_dst[:, :, None, :] + a_src[:, None, :, :] + a_edge
        logits = F.leaky_relu(logits, self.negative_slope)
        logits = logits.masked_fill(~adj[..., None], NEG)
        alpha = torch.softmax(logits, dim=2)          # over sources
        out = torch.einsum("bdsh,bshc->bdhc", alpha, xw)
        out = out.reshape(B, N, H * C) if self.concat else out.mean(dim=2)
        return out + self.bias


class GraphAttentionEncoder(nn.Module):
    """GAT(node_dim -> heads x hidden, concat) + ELU -> GAT(-> out_dim, 1 head) -> mean pool."""

    def __init__(self, node_dim: int, cfg: GATConfig, num_relations: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.num_relations = num_relations
        # type order in the table: relations..., self, none (see relations.vocab)
        if (SELF_EDGE, NONE_EDGE) != (num_relations, num_relations + 1):
            raise ValueError("edge-type table does not match the relation vocabulary")
        self.edge_type_emb = nn.Parameter(torch.randn(NUM_EDGE_TYPES, cfg.edge_dim) * 0.5)
        self.gat1 = DenseGATConv(node_dim, cfg.hidden_dim, cfg.heads, True, cfg.edge_dim, cfg.negative_slope)
        self.gat2 = DenseGATConv(cfg.hidden_dim * cfg.heads, cfg.out_dim, 1, False, cfg.edge_dim, cfg.negative_slope)

    def edge_types(self, edges: torch.Tensor, node_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Relation multi-hot (B, N_src, N_dst, R) -> edge-type multi-hot (B, N_dst, N_src, T), adjacency."""
        rel = edges.transpose(1, 2)  # (B, Nd, Ns, R)
        B, N = node_mask.shape
        eye = torch.eye(N, dtype=rel.dtype, device=rel.device)[None].expand(B, -1, -1)
        pair = (node_mask[:, :, None] & node_mask[:, None, :]).to(rel.dtype)
        has_rel = (rel.sum(-1) > 0).to(rel.dtype) * (1 - eye) * pair
        if self.cfg.context_edges:
            none = pair * (1 - eye) * (1 - has_rel)
        else:
            none = torch.zeros_like(has_rel)
        # every node (padding included, so softmax rows are never empty) gets its self-loop
        types = torch.cat([rel * pair[..., None] * (1 - eye)[..., None], eye[..., None], none[..., None]], dim=-1)
        adj = (has_rel + eye + none) > 0
        return types, adj

    def forward(self, x: torch.Tensor, edges: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
        """x (B, N, D); edges (B, N, N, R) relation multi-hot [src, dst]; node_mask (B, N) bool."""
        if not self.cfg.relations:   # the "no edges" ablation: every pair a plain context edge
            edges = torch.zeros_like(edges)
        types, adj = self.edge_types(edges, node_mask)
        edge_attr = types @ self.edge_type_emb
        h = F.elu(self.gat1(x, edge_attr, adj))
        h = self.gat2(h, edge_attr, adj)
        m = node_mask.to(h.dtype)[..., None]
        return (h * m).sum(1) / m.sum(1).clamp(min=1.0)


class SlotConcatEncoder(nn.Module):
    """The "no GNN" ablation (``GATConfig.encoder = "concat"``): the node features in their slot
    order (the gripper first, then the sub-goal's objects as it lists them), padding zeroed and
    filled up to ``max_nodes`` slots, concatenated and mapped by a two-layer MLP of the GAT's
    widths (``heads x hidden_dim``, then ``out_dim``). No message passing, no relations: the
    edges are taken and ignored, so it serves through the same graph interface."""

    def __init__(self, node_dim: int, cfg: GATConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.lin1 = nn.Linear(cfg.max_nodes * node_dim, cfg.hidden_dim * cfg.heads)
        self.lin2 = nn.Linear(cfg.hidden_dim * cfg.heads, cfg.out_dim)

    def forward(self, x: torch.Tensor, edges: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
        """x (B, N, D) with N <= max_nodes; edges unused; node_mask (B, N) bool -> (B, out_dim)."""
        B, N, D = x.shape
        x = x * node_mask.to(x.dtype)[..., None]
        x = torch.cat([x, x.new_zeros(B, self.cfg.max_nodes - N, D)], dim=1)
        return self.lin2(F.elu(self.lin1(x.reshape(B, self.cfg.max_nodes * D))))
