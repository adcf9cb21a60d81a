"""Typed sync and async clients for the planner's ``/episodes`` and ``/act`` (msgpack)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

from cbfocus import wire

MSGPACK = "application/msgpack"


class FocusClientError(RuntimeError):
    def __init__(self, status: int, error: str, field_: str | None, request_id: str | None) -> None:
        super().__init__(f"{status}: {error}" + (f" (field {field_})" if field_ else ""))
        self.status, self.error, self.field, self.request_id = status, error, field_, request_id


@dataclass
class ActResult:
    episode_id: str
    step: int
    actions: np.ndarray
    sub_goal_index: int
    sub_goal: str | None
    sub_goal_done: bool
    episode_done: bool
    policy_text: str | None = None   # the text the policy was conditioned on (the atomic skill's training text)
    graph_key: str | None = None
    completion: str | None = None
    focus: list[dict] = field(default_factory=list)        # nodes: name, role, centroid (world, m), points
    focus_edges: list[dict] = field(default_factory=list)  # src, relation, dst
    timing_ms: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> "ActResult":
        return cls(**{k: d.get(k) for k in cls.__dataclass_fields__ if k in d})


def _headers(token: str | None) -> dict[str, str]:
    h = {"Accept": MSGPACK}
    if token:
        h["Authorization"] = f"Bearer {token}"
    return h


def _result(r: httpx.Response) -> Any:
    if r.status_code >= 400:
        try:
            d = r.json()
        except ValueError:
            d = {"error": r.text[:300]}
        raise FocusClientError(r.status_code, d.get("error", ""), d.get("field"), r.headers.get("x-request-id"))
    if r.headers.get("content-type", "").startswith(MSGPACK):
        return wire.unpackb(r.content)
    return wire.loads_json(r.content)


def _episode_body(instruction: str, episode_id: str | None, scene_objects: list[str] | None,
                  observation: dict | None, return_to_start: bool | None = None) -> bytes:
    body = {"instruction": instruction, "episode_id": episode_id, "scene_objects": scene_objects,
            "observation": observation, "return_to_start": return_to_start}
    return wire.packb({k: v for k, v in body.items() if v is not None})


def _act_body(episode_id: str, step: int, observation: dict, **kw: Any) -> bytes:
    return wire.packb({"episode_id": episode_id, "step": step, "observation": observation,
                       **{k: v for k, v in kw.items() if v is not None}})


class FocusClient:
    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 30.0) -> None:
        self.http = httpx.Client(base_url=base_url, headers=_headers(token), timeout=timeout)

    def new_episode(self, instruction: str, episode_id: str | None = None, scene_objects: list[str] | None = None,
                    observation: dict | None = None, return_to_start: bool | None = None) -> dict:
        """A planner episode; with ``observation`` (as for :meth:`act`) its plan is made from that scene.
        ``return_to_start``: whether the arm goes back to its first pose between sub-goals (None:
        the planner's setting)."""
        body = _episode_body(instruction, episode_id, scene_objects, observation, return_to_start)
        return _result(self.http.post("/episodes", content=body, headers={"Content-Type": MSGPACK}))

    def act(self, episode_id: str, step: int, observation: dict, sampler: str | None = None,
            steps: int | None = None, seed: int | None = None) -> ActResult:
        r = self.http.post("/act", content=_act_body(episode_id, step, observation, sampler=sampler, steps=steps, seed=seed),
                           headers={"Content-Type": MSGPACK})
        return ActResult.from_wire(_result(r))

    def metadata(self) -> dict:
        """The planner's mode, decomposer, and the served policy's checkpoint id and shapes."""
        return _result(self.http.get("/metadata"))

    def episode(self, episode_id: str) -> dict:
        return _result(self.http.get(f"/episodes/{episode_id}"))

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "FocusClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncFocusClient:
    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 30.0) -> None:
        self.http = httpx.AsyncClient(base_url=base_url, headers=_headers(token), timeout=timeout)

    async def new_episode(self, instruction: str, episode_id: str | None = None,
                          scene_objects: list[str] | None = None, observation: dict | None = None,
                          return_to_start: bool | None = None) -> dict:
        body = _episode_body(instruction, episode_id, scene_objects, observation, return_to_start)
        r = await self.http.post("/episodes", content=body, headers={"Content-Type": MSGPACK})
        return _result(r)

    async def act(self, episode_id: str, step: int, observation: dict, sampler: str | None = None,
                  steps: int | None = None, seed: int | None = None) -> ActResult:
        r = await self.http.post("/act", content=_act_body(episode_id, step, observation, sampler=sampler, steps=steps,
                                                           seed=seed), headers={"Content-Type": MSGPACK})
        return ActResult.from_wire(_result(r))

    async def episode(self, episode_id: str) -> dict:
        return _result(await self.http.get(f"/episodes/{episode_id}"))

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self) -> "AsyncFocusClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()
