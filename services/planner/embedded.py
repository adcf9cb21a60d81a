"""The planner's stages in its own process: the same serving objects the services wrap,
called directly (no HTTP, no encoding), behind the same ``call`` as :class:`Downstream`.
Graph and policy share one loaded policy."""

from __future__ import annotations

from typing import Any

from services.common.app import InferenceExecutor, Metrics
from services.common.model import load_policy
from services.common.protocol import ServiceError, parse
from services.common.settings import StackSettings
from services.graph.protocol import EncodeRequest
from services.graph.serving import GraphServing
from services.perception.protocol import SegmentRequest
from services.perception.serving import PerceptionServing
from services.policy.protocol import PredictRequest
from services.policy.serving import PolicyServing
from services.relations.protocol import RelationsRequest
from services.relations.serving import RelationsServing


class EmbeddedDownstream:
    def __init__(self, settings: StackSettings, metrics: Metrics) -> None:
        shared = load_policy(settings)
        self.perception = PerceptionServing(settings)
        self.relations = RelationsServing(settings)
        self.policy = PolicyServing(settings, policy=shared)
        self.graph = GraphServing(settings, metrics, policy=shared)
        self.executor = InferenceExecutor(settings.inference_workers, settings.inference_queue)
        self.urls = {s: "embedded" for s in ("perception", "relations", "graph", "policy")}

    async def call(self, service: str, method: str, path: str, body: Any = None, request_id: str | None = None) -> Any:
        run = self.executor.run
        route = (service, method, path)
        if route == ("perception", "POST", "/segment"):
            return (await run(self.perception.segment, parse(SegmentRequest, body))).model_dump()
        if route == ("relations", "POST", "/relations"):
            return (await run(self.relations.relations, parse(RelationsRequest, body))).model_dump(mode="python")
        if route == ("graph", "POST", "/encode"):
            req = parse(EncodeRequest, body)
            g, stored = await self.graph.store(req.graph)
            feat, cached = await self.graph.feature(g, stored.key, run)
            return self.graph.encode_response(stored.key, g, feat, cached).model_dump()
        if route == ("policy", "POST", "/predict"):
            return (await run(self.policy.predict, parse(PredictRequest, body))).model_dump()
        if route == ("policy", "GET", "/metadata"):
            return self.policy.metadata().model_dump()
        raise ServiceError(500, f"no embedded route for {route}")

    async def close(self) -> None:
        await self.graph.redis.close()
