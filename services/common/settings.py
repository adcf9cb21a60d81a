"""Typed settings of the whole stack, from ``CBF_*`` environment variables (one class, so
every service and the launcher read the same names; the README's config table lists them)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

SERVICES = ("planner", "perception", "relations", "graph", "policy")
# the checkpoint this repository ships (trained by its own pipeline; see its MODEL_CARD.md)
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "cbf-cpu-13skills"
# the learned segmenter this repository ships (python -m cbfocus.training.segmenter; its MODEL_CARD.md)
SHIPPED_SEGMENTER = Path(__file__).resolve().parents[2] / "checkpoints" / "segmenter"
FRESH = "fresh"


class ModelPathError(ValueError):
    """A model file named outside the configured model folders."""


class StackSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CBF_", extra="ignore")

    host: str = "127.0.0.1"
    planner_port: int = 8000
    perception_port: int = 8001
    relations_port: int = 8002
    graph_port: int = 8003
    policy_port: int = 8004
    redis_port: int = 6379
    # where the planner finds the others (default: host + port above)
    perception_url: str | None = None
    relations_url: str | None = None
    graph_url: str | None = None
    policy_url: str | None = None
    redis_url: str | None = None
    # every Redis key under "<namespace>:": deployments sharing one Redis keep apart
    redis_namespace: str = Field("cbf", pattern=r"^[A-Za-z0-9_.-]{1,64}$")

    auth_token: str | None = None          # bearer token; off when unset (loopback dev)
    max_body_mb: float = 32.0
    max_array_elements: int = 16 * 1024 * 1024
    # threads running model calls (the planner: whole /act steps) off the event loop; two use both
    # cores of the reference machine, and the queue holds 64 episodes' requests before a 503
    # (bench/load.py: with one thread and 8 places the planner saturated at 4 episodes, and the
    # clients' retries after 503s took the cores from the work itself)
    inference_workers: int = 2
    inference_queue: int = 64
    torch_threads: int = 1                 # per service process; set deliberately on shared boxes
    # concurrent episodes' action chunks in one pass of the policy, at most this many (1: off;
    # cbfocus.policy.batching: a call never waits for company)
    policy_batch: int = 1
    cache_ttl_s: int = 3600
    episode_ttl_s: int = 24 * 3600
    # the planner's folder for episode states Redis did not take (a restart while Redis is down
    # finds them); unset: $CBF_CACHE/episodes; "off": memory only
    state_dir: str | None = None
    request_timeout_s: float = 10.0        # planner -> service calls
    retries: int = 2                       # bounded retries of idempotent internal calls

    segmenter: Literal["oracle", "color", "onnx", "learned"] = "oracle"
    # the learned segmenter's checkpoint folder; unset: the shipped one (SHIPPED_SEGMENTER)
    segmenter_checkpoint: str | None = None
    sam_encoder: str | None = None
    sam_decoder: str | None = None
    points_per_node: int = 100

    relations_backend: Literal["geometric", "vlm"] = "geometric"
    vlm_base_url: str | None = None
    vlm_model: str | None = None
    vlm_api_key: str | None = None
    vlm_timeout_s: float = 5.0

    # the folders every model file must lie in, after symlinks (os.pathsep-separated; compose: the
    # checkpoints volume and the image's shipped ones); unset: anywhere
    model_dirs: str | None = None
    # policy checkpoint folder; unset: the shipped one (SHIPPED_CHECKPOINT) when it is there;
    # "fresh": an untrained policy of policy_preset (a stand-in, only when asked for)
    checkpoint: str | None = None
    policy_backend: Literal["torch", "onnx"] = "onnx"
    device: str = "cpu"                    # torch backend device ("cuda" in the GPU override)
    policy_preset: Literal["paper", "cpu", "tiny"] = "cpu"  # for a fresh, untrained policy

    planner_mode: Literal["http", "embedded"] = "http"  # embedded: every stage in the planner process
    decomposer: Literal["rule", "llm"] = "rule"
    completion: Literal["geometric", "llm"] = "geometric"
    # between sub-goals, drive the arm back to the joints the episode began with (ReturnToStartConfig)
    return_to_start: bool = True
    # on that way back after a failed sub-goal, open the hand (ReturnToStartConfig.release_after_failure)
    release_after_failure: bool = True
    # beyond the paper: once the plan's last sub-goal has had its turn, try each failed one once more
    # (RetryConfig; the paper scores first attempts only)
    retry_failed: bool = False
    llm_base_url: str | None = None
    llm_model: str | None = None
    llm_api_key: str | None = None
    llm_timeout_s: float = 5.0

    def policy_checkpoint(self) -> str | None:
        """The checkpoint folder to serve, or None for the fresh stand-in."""
        if self.checkpoint == FRESH:
            return None
        if self.checkpoint:
            return self.confined(self.checkpoint, "CBF_CHECKPOINT")
        shipped = (SHIPPED_CHECKPOINT / "config.json").is_file()
        return self.confined(str(SHIPPED_CHECKPOINT), "the shipped checkpoint") if shipped else None

    def confined(self, path: str, var: str) -> str:
        """``path`` itself, when it lies in one of the model folders (``CBF_MODEL_DIRS``) once
        symlinks and ``..`` are resolved, or when none are set; otherwise :class:`ModelPathError`."""
        if not self.model_dirs:
            return path
        real = os.path.realpath(path)
        roots = [os.path.realpath(r) for r in self.model_dirs.split(os.pathsep) if r]
        if any(os.path.commonpath([real, r]) == r for r in roots):
            return path
        raise ModelPathError(f"{var}={path!r} lies outside the model folders (CBF_MODEL_DIRS={self.model_dirs!r})"
                             + (f": it resolves to {real!r}" if real != os.path.abspath(path) else ""))

    def model_paths(self) -> dict[str, str]:
        """The model files this configuration loads, by the variable that names them (each confined)."""
        out = {}
        ckpt = self.policy_checkpoint()
        if ckpt:
            out["CBF_CHECKPOINT"] = ckpt
        if self.segmenter == "learned":
            out["CBF_SEGMENTER_CHECKPOINT"] = self.confined(self.segmenter_checkpoint or str(SHIPPED_SEGMENTER),
                                                            "CBF_SEGMENTER_CHECKPOINT")
        if self.segmenter == "onnx":
            for var, p in (("CBF_SAM_ENCODER", self.sam_encoder), ("CBF_SAM_DECODER", self.sam_decoder)):
                if p:
                    out[var] = self.confined(p, var)
        return out

    def spill_dir(self) -> str | None:
        if self.state_dir == "off":
            return None
        if self.state_dir:
            return self.state_dir
        from cbfocus.policy.backends import cache_dir
        return str(cache_dir() / "episodes")

    def port(self, service: str) -> int:
        return getattr(self, f"{service}_port")

    def url(self, service: str) -> str:
        return getattr(self, f"{service}_url", None) or f"http://{self.host}:{self.port(service)}"

    def redis(self) -> str:
        return self.redis_url or f"redis://{self.host}:{self.redis_port}/0"

    @property
    def max_body_bytes(self) -> int:
        return int(self.max_body_mb * 1024 * 1024)
