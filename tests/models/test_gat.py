import pytest
import torch
from torch_geometric.nn import GATConv

from cbfocus.config import GATConfig
from cbfocus.models.gat import DenseGATConv, GraphAttentionEncoder, SlotConcatEncoder

R = 6


def test_dense_gat_matches_pyg_gatconv_with_edge_features():
    torch.manual_seed(0)
    N, F, C, H, E = 5, 12, 7, 4, 3
    for concat in (True, False):
        pyg = GATConv(F, C, heads=H, concat=concat, edge_dim=E, add_self_loops=False)
        dense = DenseGATConv(F, C, H, concat, E)
        with torch.no_grad():
            dense.lin.weight.copy_(pyg.lin.weight)
            dense.att_src.copy_(pyg.att_src)
            dense.att_dst.copy_(pyg.att_dst)
            dense.lin_edge.weight.copy_(pyg.lin_edge.weight)
            dense.att_edge.copy_(pyg.att_edge)
            dense.bias.copy_(pyg.bias)
        x = torch.randn(N, F)
        pairs = [(0, 1), (1, 2), (2, 0), (3, 1), (4, 4), (1, 4)] + [(i, i) for i in range(4)]
        src = torch.tensor([s for s, _ in pairs])
        dst = torch.tensor([d for _, d in pairs])
        ea = torch.randn(len(pairs), E)
        ref = pyg(x, torch.stack([src, dst]), ea)
        adj = torch.zeros(1, N, N, dtype=torch.bool)
        attr = torch.zeros(1, N, N, E)
        adj[0, dst, src] = True
        attr[0, dst, src] = ea
        out = dense(x[None], attr, adj)[0]
        assert (out - ref).abs().max().item() < 1e-5


def _encoder(**kw):
    torch.manual_seed(1)
    return GraphAttentionEncoder(16, GATConfig(hidden_dim=8, heads=4, out_dim=12, edge_dim=6, **kw), R).eval()


def _graph(n=3, nmax=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, nmax, 16, generator=g)
    mask = torch.zeros(1, nmax, dtype=torch.bool)
    mask[0, :n] = True
    edges = torch.zeros(1, nmax, nmax, R)
    return x, edges, mask


def test_edges_change_the_feature():
    enc = _encoder()
    x, edges, mask = _graph()
    base = enc(x, edges, mask)
    e1 = edges.clone()
    e1[0, 0, 1, 0] = 1  # gripper grasping node 1
    e2 = edges.clone()
    e2[0, 1, 2, 1] = 1  # node 1 inside node 2
    f1, f2 = enc(x, e1, mask), enc(x, e2, mask)
    assert (f1 - base).abs().max() > 1e-4
    assert (f2 - base).abs().max() > 1e-4
    assert (f1 - f2).abs().max() > 1e-4
    # same nodes, same relation, reversed direction: different feature too
    e3 = edges.clone()
    e3[0, 2, 1, 1] = 1
    assert (enc(x, e3, mask) - f2).abs().max() > 1e-4
    # also without context edges
    enc2 = _encoder(context_edges=False)
    assert (enc2(x, e1, mask) - enc2(x, edges, mask)).abs().max() > 1e-4


def test_permutation_invariance_and_padding():
    enc = _encoder()
    x, edges, mask = _graph(n=4, nmax=6)
    edges[0, 0, 1, 0] = 1
    edges[0, 2, 3, 2] = 1
    edges[0, 3, 1, 4] = 1
    f = enc(x, edges, mask)
    perm = torch.tensor([3, 0, 2, 1, 4, 5])
    xp = x[:, perm]
    ep = edges[:, perm][:, :, perm]
    assert (enc(xp, ep, mask[:, perm]) - f).abs().max() < 1e-5
    # padding content and count do not matter
    x2 = x.clone()
    x2[0, 4:] = 100.0
    assert (enc(x2, edges, mask) - f).abs().max() < 1e-5
    xs, es, ms = x[:, :4], edges[:, :4, :4], mask[:, :4]
    assert (enc(xs, es, ms) - f).abs().max() < 1e-5


def test_variable_node_counts_in_one_batch():
    enc = _encoder()
    x = torch.randn(3, 7, 16)
    mask = torch.zeros(3, 7, dtype=torch.bool)
    for b, n in enumerate((1, 3, 7)):
        mask[b, :n] = True
    out = enc(x, torch.zeros(3, 7, 7, R), mask)
    assert out.shape == (3, 12) and torch.isfinite(out).all()
    single = enc(x[1:2, :3], torch.zeros(1, 3, 3, R), mask[1:2, :3])
    assert (single - out[1:2]).abs().max() < 1e-5


def test_the_no_edges_ablation_never_reads_the_relations():
    """``relations=False``: the same feature whatever relations hold, and the same as the GAT's
    on a graph without relations (every pair a context edge)."""
    enc = _encoder(relations=False)
    x, edges, mask = _graph()
    e1 = edges.clone()
    e1[0, 0, 1, 0] = 1
    e1[0, 1, 2, 1] = 1
    assert (enc(x, e1, mask) - enc(x, edges, mask)).abs().max() < 1e-6
    assert (enc(x, edges, mask) - _encoder()(x, edges, mask)).abs().max() < 1e-6   # the GAT with no relations
    with pytest.raises(ValueError, match="context_edges"):
        GATConfig(relations=False, context_edges=False)


def test_the_no_gnn_ablation_reads_the_slots_in_order():
    """``encoder="concat"``: node features concatenated in slot order, so swapping two nodes
    changes the feature (no permutation invariance), relations are ignored, and padding (its
    content, its count up to max_nodes) does not matter."""
    torch.manual_seed(1)
    cfg = GATConfig(encoder="concat", hidden_dim=8, heads=4, out_dim=12, max_nodes=6)
    enc = SlotConcatEncoder(16, cfg).eval()
    x, edges, mask = _graph(n=4, nmax=6)
    f = enc(x, edges, mask)
    assert f.shape == (1, 12)
    perm = torch.tensor([0, 2, 1, 3, 4, 5])
    assert (enc(x[:, perm], edges, mask) - f).abs().max() > 1e-4
    e1 = edges.clone()
    e1[0, 0, 1, 0] = 1
    assert (enc(x, e1, mask) - f).abs().max() < 1e-6
    x2 = x.clone()
    x2[0, 4:] = 100.0
    assert (enc(x2, edges, mask) - f).abs().max() < 1e-6
    assert (enc(x[:, :4], edges[:, :4, :4], mask[:, :4]) - f).abs().max() < 1e-6
