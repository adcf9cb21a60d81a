"""The planner's calls to the other services: msgpack, timeouts, bounded retries of
connection failures, request-id propagation. A service that cannot be reached gives a 503
naming it; a 4xx from a service is passed on with its message and field.

The calls are synchronous: the planner runs the library's episode runner in worker threads,
and the runner calls its stages (:class:`HttpStages`) in turn."""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import httpx
import numpy as np
from pydantic import ValidationError

from cbfocus import wire
from cbfocus.graph.builder import SCENE, FocusObject, infer_edges
from cbfocus.graph.scene_graph import Edge, Node, SceneGraph
from cbfocus.planner.completion import CompletionContext, CompletionResult
from cbfocus.relations.base import RelationBackend
from cbfocus.runner import Encoded, Observation, PolicyInfo, PredictOptions
from services.common.protocol import MSGPACK_TYPES, ServiceError, check_goals
from services.common.settings import StackSettings

MSGPACK = MSGPACK_TYPES[0]
SERVICES = ("perception", "relations", "graph", "policy")
log = logging.getLogger("cbfocus.services")


class Downstream:
    def __init__(self, settings: StackSettings) -> None:
        self.headers = {"Accept": MSGPACK}
        if settings.auth_token:
            self.headers["Authorization"] = f"Bearer {settings.auth_token}"
        self.client = httpx.Client(timeout=settings.request_timeout_s, headers=self.headers)
        self.urls = {s: settings.url(s) for s in SERVICES}
        self.retries = settings.retries

    def call(self, service: str, method: str, path: str, body: Any = None, request_id: str | None = None) -> Any:
        url = self.urls[service] + path
        headers = {"X-Request-ID": request_id} if request_id else {}
        content = None
        if body is not None:
            content = wire.packb(body)
            headers["Content-Type"] = MSGPACK
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                r = self.client.request(method, url, content=content, headers=headers)
            except (httpx.ConnectError, httpx.ReadError, httpx.RemoteProtocolError, httpx.TimeoutException) as exc:
                last = exc
                time.sleep(0.05 * (2 ** attempt))
                continue
            if r.status_code >= 500:
                detail = _detail(r)
                if r.status_code == 503 and attempt < self.retries:
                    time.sleep(0.05 * (2 ** attempt))
                    continue
                raise ServiceError(503, f"{service} service failed ({r.status_code}): {detail.get('error')}")
            if r.status_code >= 400:
                d = _detail(r)
                raise ServiceError(r.status_code, f"{service}: {d.get('error')}", d.get("field"))
            return wire.unpackb(r.content) if r.headers.get("content-type", "").startswith(MSGPACK) else r.json()
        raise ServiceError(503, f"{service} service unavailable at {self.urls[service]}: {type(last).__name__}: {last}")

    def close(self) -> None:
        self.client.close()


def _detail(r: httpx.Response) -> dict:
    try:
        d = r.json()
        return d if isinstance(d, dict) else {"error": str(d)}
    except ValueError:
        return {"error": r.text[:200]}


def _frames(obs: Observation) -> list[dict]:
    out = []
    for f in obs.frames:
        d = {"depth": f.depth, "intrinsics": f.camera.intrinsics, "extrinsics": f.camera.cam2world, "far": f.camera.far}
        if f.rgb is not None:
            d["rgb"] = f.rgb
        for k in ("segmentation", "id_to_name", "boxes"):
            if f.extras.get(k) is not None:
                d[k] = f.extras[k]
        out.append(d)
    return out


class HttpStages:
    """The runner's stages over HTTP: perception, graph and policy are services; completion
    runs in the planner. Relations are the relations service's with the ``vlm`` backend (it
    holds the model client and judges the image); the ``geometric`` backend is a cheap pure
    function of the node points, so it runs here (``relations`` given) and the points do not
    cross the wire a third time. One instance per request (it carries the request id)."""

    def __init__(self, down: Downstream, detector, settings: StackSettings, meta: "PolicyMeta",
                 request_id: str | None = None, relations: RelationBackend | None = None) -> None:
        self.down, self.detector, self.settings, self.meta, self.rid = down, detector, settings, meta, request_id
        self.relations = relations

    def info(self) -> PolicyInfo:
        return self.meta.get(self.down, self.rid)

    def perceive(self, obs: Observation, objects: list[FocusObject] | None,
                 scene: list[str] | None = None) -> list[Node]:
        body = {"frames": _frames(obs), "points_per_node": self.info().points_per_node, "keep_hidden": True}
        if objects is not None:
            body["objects"] = [{"name": o.name, "role": o.role.value} for o in objects]
        if scene is not None:
            body["scene"] = list(scene)
        if obs.gripper is not None:
            body["gripper"] = {"width": float(obs.gripper.width), "closing": bool(obs.gripper.closing),
                               **({"tcp_pose": obs.tcp_pose} if obs.tcp_pose is not None else
                                  {"position": np.asarray(obs.gripper.position, float).tolist()})}
        try:
            seg = self.down.call("perception", "POST", "/segment", body, self.rid)
        except ServiceError as exc:   # the observation's parts, as the planner's client named them
            if exc.field and exc.field.split(".")[0] in ("frames", "gripper"):
                exc.field = f"observation.{exc.field}"
            raise
        return [Node(n["name"], n["role"], n["points"], n["mask_area"], n.get("color")) for n in seg["nodes"]]

    def scene_points(self, obs: Observation) -> Node:
        info = self.info()
        if info.workspace is None:
            raise ServiceError(503, f"the policy service's {info.type!r} policy names no workspace: it is not "
                                    "served points")
        body = {"frames": _frames(obs), "points": info.points_per_node,
                "lo": list(info.workspace.lo), "hi": list(info.workspace.hi)}
        try:
            out = self.down.call("perception", "POST", "/scene_points", body, self.rid)
        except ServiceError as exc:
            if exc.field and exc.field.split(".")[0] == "frames":
                exc.field = f"observation.{exc.field}"
            elif exc.status < 500:   # the box or the count: the policy's, not anything the client sent
                raise ServiceError(502, f"perception refused the policy's points request: {exc}") from None
            raise
        return Node(SCENE, "object", out["points"], out["mask_area"])

    def relate(self, nodes: list[Node], obs: Observation) -> list[Edge]:
        if self.relations is not None:   # goals checked as the relations service checks them
            goals = check_goals(obs.goals, {n.name for n in nodes if n.role.value != "gripper"})
            return infer_edges(self.relations, nodes, obs.gripper, goals).edges
        g = obs.gripper
        body = {"objects": [{"name": n.name, "points": n.points} for n in nodes if n.role.value != "gripper"],
                "goals": {k: np.asarray(v, float).tolist() for k, v in obs.goals.items()},
                "gripper": None if g is None else {"position": np.asarray(g.position, float).tolist(),
                                                   "width": float(g.width), "closing": bool(g.closing)}}
        if self.settings.relations_backend == "vlm" and obs.rgb is not None:
            body["rgb"] = obs.rgb   # the VLM judges from the image, not from names only
        rel = self.down.call("relations", "POST", "/relations", body, self.rid)
        return [Edge(e["src"], e["dst"], e["relation"]) for e in rel["edges"]]

    def encode(self, graph: SceneGraph) -> Encoded:
        enc = self.down.call("graph", "POST", "/encode", {"graph": {
            "episode_id": graph.meta.episode_id, "frame": graph.meta.frame, "sub_goal": graph.meta.sub_goal,
            "nodes": [{"name": n.name, "role": n.role.value, "points": n.points, "mask_area": n.mask_area}
                      for n in graph.nodes],
            "edges": [{"src": e.src, "dst": e.dst, "relation": e.relation.value} for e in graph.edges],
            "robot_state": graph.robot_state}}, self.rid)
        self.meta.check("graph", enc.get("checkpoint_id"), self.down, self.rid)
        return Encoded(np.asarray(enc["feature"], np.float32), enc["key"], bool(enc.get("cached")))

    def predict(self, features: np.ndarray, states: np.ndarray, text: str, options: PredictOptions) -> np.ndarray:
        pred = self.down.call("policy", "POST", "/predict", {
            "features": features.astype(np.float32), "states": states.astype(np.float32), "text": text,
            "sampler": options.sampler, "steps": options.steps, "seed": options.seed}, self.rid)
        self.meta.check("policy", pred.get("checkpoint_id"), self.down, self.rid)
        if options.sampler is None and options.steps is None:   # the policy's defaults: are they the cached ones?
            self.meta.check_sampling(pred.get("sampler"), pred.get("steps"), pred.get("texts_digest", ""),
                                     pred.get("action_smoothing", 1))
        return pred["executable"]

    def complete(self, ctx: CompletionContext) -> CompletionResult:
        return self.detector.check(ctx)


class PolicyMeta:
    """The policy service's ``/metadata``, read once and again when the policy's checkpoint
    changes. The graph features and the policy must come from one checkpoint: a graph service
    on other weights than the policy service is a 503 naming both ids."""

    def __init__(self, segmenter: str = "oracle") -> None:
        """``segmenter``: the stack's (``CBF_SEGMENTER``); a policy trained on another kind's
        masks is logged as a warning when its metadata is read."""
        self._meta: PolicyInfo | None = None
        self._lock = threading.Lock()
        self.segmenter = segmenter

    def get(self, down: Downstream, rid: str | None = None) -> PolicyInfo:
        with self._lock:
            if self._meta is None:
                doc = down.call("policy", "GET", "/metadata", request_id=rid)
                try:
                    self._meta = PolicyInfo.model_validate(doc)
                except ValidationError as exc:
                    raise ServiceError(502, f"the policy service's /metadata is not a policy description: "
                                            f"{exc.errors()[0]['msg']} ({'.'.join(map(str, exc.errors()[0]['loc']))})",
                                       None) from None
                if warning := self._meta.segmenter_mismatch(self.segmenter):
                    log.warning(warning)
            return self._meta

    def check_sampling(self, sampler: str | None, steps: int | None, digest: str = "", smoothing: int = 1) -> None:
        """A policy service restarted on the same weights with other default sampling or skill
        texts (a re-release keeps the weights' id): re-read its metadata."""
        with self._lock:
            m = self._meta
            if m is not None and ((m.sampler, m.denoise_steps, m.action_smoothing) != (sampler, steps, smoothing)
                                  or m.texts_digest != digest):
                self._meta = None

    def check(self, service: str, checkpoint_id: str | None, down: Downstream, rid: str | None) -> None:
        want = self.get(down, rid).checkpoint_id
        if checkpoint_id == want:
            return
        if service == "policy":   # the policy service was restarted with other weights: re-read its metadata
            with self._lock:
                self._meta = None
            return
        raise ServiceError(503, f"the graph service runs checkpoint {checkpoint_id!r} and the policy service "
                                f"{want!r}: start both on the same checkpoint")
