"""Serving logic of the graph service: build and store focused scene graphs, encode them
with the GAT, cache graphs and features in Redis (bypassed while Redis is down)."""

from __future__ import annotations


import numpy as np

from cbfocus import wire
from cbfocus.graph.render import overlay_png, topdown_png
from cbfocus.graph.scene_graph import Edge, FrameMeta, Node, SceneGraph
from cbfocus.perception.camera import Camera
from cbfocus.policy.policy import PolicyInputError
from services.common.app import Metrics
from services.common.model import load_policy
from services.common.protocol import ServiceError, check_array
from services.common.settings import StackSettings
from services.common.store import RedisStore, graph_key
from services.graph.protocol import EncodeResponse, GraphRequest, GraphResponse


def to_scene_graph(req: GraphRequest, state_dim: int, field: str = "graph") -> SceneGraph:
    nodes = []
    for i, n in enumerate(req.nodes):
        pts = check_array(n.points, f"{field}.nodes.{i}.points", dtypes=("float",), shape=(None, 3), finite=True)
        if len(pts) == 0:
            raise ServiceError(422, "a node needs at least one point", f"{field}.nodes.{i}.points")
        nodes.append(Node(n.name, n.role, pts, n.mask_area))
    state = check_array(req.robot_state, f"{field}.robot_state", dtypes=("float",), shape=(state_dim,), finite=True)
    try:
        return SceneGraph(nodes, [Edge(e.src, e.dst, e.relation) for e in req.edges],
                          FrameMeta(req.episode_id, req.frame, req.sub_goal), state)
    except ValueError as exc:
        raise ServiceError(422, str(exc), f"{field}.edges" if "edge" in str(exc) else f"{field}.nodes") from None


class GraphServing:
    def __init__(self, settings: StackSettings, metrics: Metrics, policy=None) -> None:
        """``policy``: share an already loaded policy."""
        self.settings, self.metrics = settings, metrics
        self.policy = policy or load_policy(settings)
        self.redis = RedisStore(settings.redis(), namespace=settings.redis_namespace)
        self.ttl = settings.cache_ttl_s

    @property
    def state_dim(self) -> int:
        return self.policy.cfg.state_dim

    async def store(self, req: GraphRequest, field: str = "graph") -> tuple[SceneGraph, GraphResponse]:
        g = to_scene_graph(req, self.state_dim, field)
        if len(g.nodes) > self.policy.cfg.gat.max_nodes:
            raise ServiceError(422, f"at most {self.policy.cfg.gat.max_nodes} nodes", f"{field}.nodes")
        digest = g.digest()
        key = graph_key(req.episode_id, req.frame, req.sub_goal, digest)
        stored = await self.redis.set(f"graph:{key}", g.to_msgpack(), self.ttl)
        if req.overlay is not None and stored:
            png = self.render_overlay(g, req, field)
            await self.redis.set(f"png:{key}", png, self.ttl)
        return g, GraphResponse(key=key, digest=digest, stored=stored)

    def render_overlay(self, g: SceneGraph, req: GraphRequest, field: str) -> bytes:
        o = req.overlay
        rgb = check_array(o.rgb, f"{field}.overlay.rgb", dtypes=("uint8",), ndim=3)
        K = check_array(o.intrinsics, f"{field}.overlay.intrinsics", dtypes=("float",), shape=(3, 3), finite=True)
        T = check_array(o.extrinsics, f"{field}.overlay.extrinsics", dtypes=("float",), shape=(4, 4), finite=True)
        return overlay_png(g, rgb, Camera(K, T))

    async def load(self, key: str) -> SceneGraph:
        raw = await self.redis.get(f"graph:{key}")
        if raw is None:
            raise ServiceError(404, f"no graph {key!r} (expired, never stored, or Redis is down)", "key")
        return SceneGraph.from_msgpack(raw)

    async def png(self, key: str) -> bytes:
        raw = await self.redis.get(f"png:{key}")
        return raw if raw is not None else topdown_png(await self.load(key))

    def _encode(self, g: SceneGraph) -> np.ndarray:
        try:
            return self.policy.graph_features([g])[0]
        except PolicyInputError as exc:
            raise ServiceError(422, str(exc), "graph") from None

    async def feature(self, g: SceneGraph, key: str, run) -> tuple[np.ndarray, bool]:
        fkey = f"feat:{self.policy.checkpoint_id}:{g.digest()}"
        raw = await self.redis.get(fkey)
        if raw is not None:
            self.metrics.cache.labels("feature", "hit").inc()
            return wire.unpackb(raw), True
        self.metrics.cache.labels("feature", "miss" if not self.redis.degraded else "bypass").inc()
        feat = await run(self._encode, g)
        await self.redis.set(fkey, wire.packb(feat), self.ttl)
        return feat, False

    def encode_response(self, key: str, g: SceneGraph, feat: np.ndarray, cached: bool) -> EncodeResponse:
        return EncodeResponse(key=key, digest=g.digest(), feature=feat, cached=cached,
                              checkpoint_id=self.policy.checkpoint_id)
