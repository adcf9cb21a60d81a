"""DP3 (3D Diffusion Policy, Ze et al. 2024), the paper's point-cloud baseline: the whole scene's
points with no segmentation (the workspace crop, farthest-point sampled to the policy's
``points_per_node``: :class:`~cbfocus.graph.builder.ScenePointsBuilder`), one DP3 PointNet over
them, its feature concatenated with the robot state's and the skill text's, and the same
conditional U-Net and action chunks as the scene-graph policy.

- config: :class:`~cbfocus.config.PolicyConfig` with one node, no relations and the slot
  concatenation in place of the GAT (so the graph encoder is the PointNet feature and a projection),
  and ``workspace`` (the crop);
- network: :class:`~cbfocus.models.policy_net.FocusPolicyNet` on that config: the node encoder is
  DP3's PointNet (LayerNorm, max-pool, projection) with the state MLP, as DP3's encoder;
- observation: ``points`` (the runner asks the perception stage for the whole scene's points);
- ONNX export: the scene-graph policy's (one node).
"""

from cbfocus.policies.registry import PolicyType


def _configure(cfg):
    gat = cfg.gat.model_copy(update={"encoder": "concat", "relations": False, "max_nodes": 1})
    return cfg.model_copy(update={"gat": type(cfg.gat).model_validate(gat.model_dump())})


def _build(cfg):
    from cbfocus.models.policy_net import FocusPolicyNet

    if cfg.gat.max_nodes != 1 or cfg.gat.encoder != "concat":
        raise ValueError("a dp3 policy's graph is one node of the whole scene's points, through the slot "
                         f"concatenation; got max_nodes {cfg.gat.max_nodes}, encoder {cfg.gat.encoder!r}")
    return FocusPolicyNet(cfg)


POLICY_TYPE = PolicyType("dp3", observation="points", build_net=_build, configure=_configure,
                         description="DP3: the whole scene's cropped points, one PointNet, no segmentation")
