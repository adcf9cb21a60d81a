"""The paper's policy: the focused scene graph of the current sub-goal, each node a DP3 PointNet
feature, typed relation edges, a 2-layer GAT; its feature, the robot state and the sub-goal
text condition the U-Net that denoises the action chunk.

- config: :class:`~cbfocus.config.PolicyConfig` (its ``pointnet``, ``node`` and ``gat`` parts are
  this type's own; ``gat.encoder`` and ``gat.relations`` give the paper's ablations);
- network: :class:`~cbfocus.models.policy_net.FocusPolicyNet` (its parts in :mod:`cbfocus.models`);
- ONNX export: :func:`~cbfocus.policy.backends.export_onnx` (the graph encoder, the text part,
  the FiLM cache and the denoiser, shared by every graph-observation type).
"""

from cbfocus.policies.registry import PolicyType


def _build(cfg):
    from cbfocus.models.policy_net import FocusPolicyNet

    return FocusPolicyNet(cfg)


POLICY_TYPE = PolicyType("scene_graph", observation="graph", build_net=_build,
                         description="focused scene graph: DP3 PointNet nodes, typed edges, 2-layer GAT")
