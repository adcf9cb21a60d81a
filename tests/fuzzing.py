"""Schema fuzzing of every service of a running stack, from each service's own OpenAPI spec.

For every POST route with a request body, two kinds of bodies, each sent as JSON and as msgpack:

* bodies drawn from the route's JSON schema (``hypothesis-jsonschema`` over the schema the
  service publishes in ``/openapi.json``): mostly wrong in some deep place, they exercise the
  decoding and validation;
* a valid body with one part replaced by a hostile value (NaN and inf, huge and negative numbers,
  empty and wrongly shaped arrays, arrays of other dtypes, control and unicode characters, small
  nested lists and maps, a dropped or an unknown key): they reach the code behind the validation.
  (Nesting bombs and malformed wire payloads are tests of their own: tests/services/test_bad_input.py.)
  A body the client cannot encode one way (a lone surrogate has no UTF-8) is counted as skipped.

Every answer must be below 500, and every rejection a JSON body with an ``error`` and the
``field`` at fault (named, for a 422). The valid bodies themselves must be served (so that the
mutations start from bodies that reach the code). After the run every service still answers
``/readyz``.

    python -m tests.fuzzing [--examples 500] [--seed 0]     # starts its own stack (make fuzz)

The last line is ``fuzz: requests N 2xx A 4xx B 5xx C unnamed_fields D timeouts E dead_services F
skipped G``.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import httpx
import numpy as np

from cbfocus import wire
from cbfocus.scenes import bin_scene, default_cameras, observation

MP = {"Content-Type": "application/msgpack", "Accept": "application/msgpack"}
JS = {"Content-Type": "application/json"}
INSTRUCTION = "put the blue cube into the bin so that only the blue cube remains inside"
SERVICES = ("planner", "perception", "relations", "graph", "policy")


@dataclass
class Tally:
    counts: Counter = field(default_factory=Counter)
    problems: list[str] = field(default_factory=list)

    def line(self) -> str:
        c = self.counts
        return (f"fuzz: requests {c['requests']} 2xx {c['2xx']} 4xx {c['4xx']} 5xx {c['5xx']} "
                f"unnamed_fields {c['unnamed']} timeouts {c['timeouts']} dead_services {c['dead']} "
                f"skipped {c['skipped']}")


def check(r: httpx.Response, where: str, tally: Tally) -> None:
    tally.counts["requests"] += 1
    if r.status_code >= 500:
        tally.counts["5xx"] += 1
        tally.problems.append(f"{where}: {r.status_code} {r.text[:300]}")
        return
    if r.status_code < 400:
        tally.counts["2xx"] += 1
        return
    tally.counts["4xx"] += 1
    try:
        body = r.json()
    except ValueError:
        body = None
    if not isinstance(body, dict) or not isinstance(body.get("error"), str) or not body["error"] or "field" not in body:
        tally.counts["unnamed"] += 1
        tally.problems.append(f"{where}: {r.status_code} without an error body naming the field: {r.text[:300]}")
    elif r.status_code == 422 and not body["field"]:
        tally.counts["unnamed"] += 1
        tally.problems.append(f"{where}: 422 naming no field: {body}")


def encodings(body: Any) -> list[tuple[str, bytes | None, dict]]:
    """The body as JSON and as msgpack (None where it cannot be encoded that way: a lone
    surrogate has no UTF-8, a NaN no JSON)."""
    out = []
    try:
        out.append(("json", json.dumps(wire.to_jsonable(body), allow_nan=True).encode(), JS))
    except (TypeError, ValueError, UnicodeEncodeError):
        out.append(("json", None, JS))
    try:
        out.append(("msgpack", wire.packb(body), MP))
    except (TypeError, ValueError, UnicodeEncodeError, OverflowError):
        out.append(("msgpack", None, MP))
    return out


# ---- hostile values for the mutations -----------------------------------------------------
def hostile_values():
    from hypothesis import strategies as st

    floats = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -0.0, 1e-320])
    arrays = st.sampled_from([
        np.zeros((0,), np.float32), np.zeros((0, 3), np.float32), np.full((2, 3), np.nan, np.float32),
        np.full((4, 4), np.inf), np.zeros((1, 1, 1, 1, 1), np.float32), np.arange(7, dtype=np.int64),
        np.array([True, False]), np.zeros((2, 2), np.uint8), np.zeros((3, 2), np.int8),
        np.zeros((5, 3), np.float16),
    ])
    texts = st.sampled_from(["", " ", "\x00", "\x1b[31m", "é" * 50, "🤖" * 20, "a" * 200_000, "\u202e" + "cube",
                             "bin\nbin", "nan", "{}"])
    atoms = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), floats, texts, arrays)
    return st.recursive(atoms, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(texts, inner, max_size=3)), max_leaves=8)


def paths(x: Any, prefix: tuple = ()) -> list[tuple]:
    """Every place in a nested body (dict keys and list indices), the body itself first."""
    out = [prefix]
    if isinstance(x, dict):
        for k, v in x.items():
            out += paths(v, prefix + (k,))
    elif isinstance(x, list):
        for i, v in enumerate(x[:3]):
            out += paths(v, prefix + (i,))
    return out


def mutate(body: Any, path: tuple, how: str, value: Any) -> Any:
    """``body`` with the part at ``path`` replaced by ``value`` ("replace"), dropped ("drop", a
    key) or beside an unknown key ("extra")."""
    if not path:
        return value if how == "replace" else body
    body = dict(body) if isinstance(body, dict) else list(body)
    head, rest = path[0], path[1:]
    if rest:
        body[head] = mutate(body[head], rest, how, value)
    elif how == "drop" and isinstance(body, dict):
        body.pop(head)
    elif how == "extra" and isinstance(body, dict):
        body["unknown_field"] = value
    else:
        body[head] = value
    return body


# ---- the routes ---------------------------------------------------------------------------
def valid_bodies(urls: dict[str, str]) -> dict[tuple[str, str], Callable[[], Any]]:
    """A valid body for each POST route (a fresh episode for the planner's /act)."""
    obs = observation(bin_scene(), default_cameras(32), 32)
    meta = httpx.get(urls["policy"] + "/metadata", timeout=60).json()
    G, S = meta["graph_feature_dim"], meta["state_dim"]

    def act():
        eid = httpx.post(urls["planner"] + "/episodes", json={"instruction": INSTRUCTION}, timeout=60).json()["episode_id"]
        return {"episode_id": eid, "step": 0, "observation": obs, "seed": 0}

    graph = {"episode_id": "fuzz", "frame": 0, "sub_goal": "put the blue cube into the bin",
             "nodes": [{"name": "gripper", "role": "gripper", "points": np.zeros((32, 3), np.float32)},
                       {"name": "blue cube", "role": "object", "points": np.full((32, 3), 0.1, np.float32)}],
             "edges": [{"src": "gripper", "dst": "blue cube", "relation": "next_to"}],
             "robot_state": np.zeros(S, np.float32)}
    return {
        ("planner", "/episodes"): lambda: {"instruction": INSTRUCTION, "observation": obs},
        ("planner", "/act"): act,
        ("perception", "/segment"): lambda: {"frames": obs["frames"], "objects": [{"name": "blue cube"}],
                                             "gripper": obs["gripper"]},
        ("perception", "/scene_points"): lambda: {"frames": obs["frames"], "points": 64, "lo": [-0.45, -0.5, 0.004],
                                                  "hi": [0.45, 0.5, 0.6]},
        ("relations", "/relations"): lambda: {"objects": [{"name": "cube", "points": np.zeros((4, 3), np.float32)},
                                                          {"name": "bin", "points": np.ones((4, 3), np.float32)}]},
        ("graph", "/graphs"): lambda: graph,
        ("graph", "/encode"): lambda: {"graph": graph},
        ("policy", "/predict"): lambda: {"features": np.zeros((2, G), np.float32), "states": np.zeros((2, S), np.float32),
                                         "text": "put the blue cube into the bin"},
    }


def body_routes(urls: dict[str, str]) -> list[tuple[str, str, dict]]:
    """(service, path, request-body JSON schema) of every POST route each service publishes."""
    out = []
    for s in SERVICES:
        spec = httpx.get(urls[s] + "/openapi.json", timeout=60).json()
        for path, ops in spec["paths"].items():
            schema = ops.get("post", {}).get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema")
            if schema is not None:
                out.append((s, path, schema))
    return out


def fuzz_route(client: httpx.Client, url: str, name: str, schema_bodies, base: Callable[[], Any], hostile, cfg,
               seed: int, tally: Tally) -> None:
    """One route: its valid body (which must be served), bodies from its schema, mutations of the
    valid body; each as JSON and as msgpack."""
    from hypothesis import given
    from hypothesis import seed as hseed
    from hypothesis import strategies as st

    def send(body, kind):
        for enc, content, headers in encodings(body):
            if content is None:
                tally.counts["skipped"] += 1
                continue
            try:
                r = client.post(url, content=content, headers=headers)
            except httpx.TimeoutException:
                tally.counts["timeouts"] += 1
                tally.problems.append(f"{name} {kind}/{enc}: no answer within {client.timeout.read} s")
                continue
            check(r, f"{name} {kind}/{enc}", tally)

    for enc, content, headers in encodings(base()):   # the body every mutation starts from is served
        r = client.post(url, content=content, headers=headers)
        tally.counts["valid_2xx" if r.status_code < 300 else "valid_refused"] += 1
        if r.status_code >= 300:
            tally.problems.append(f"{name} valid/{enc}: {r.status_code} {r.text[:300]}")

    @hseed(seed)
    @cfg
    @given(schema_bodies)
    def from_the_schema(body):
        send(body, "schema")

    @hseed(seed)
    @cfg
    @given(st.data())
    def mutated(data):
        body = base()
        where = data.draw(st.sampled_from(paths(body)))
        how = data.draw(st.sampled_from(["replace", "replace", "replace", "drop", "extra"]))
        send(mutate(body, where, how, data.draw(hostile)), f"mutation {how} {'.'.join(map(str, where))}")

    from_the_schema()
    mutated()


def run(urls: dict[str, str], examples: int = 20, seed: int = 0, log: Callable[[str], None] = lambda s: None) -> Tally:
    """``examples`` bodies from each route's schema and as many mutations of its valid body, each
    sent as JSON and as msgpack; then every service's ``/readyz``."""
    from hypothesis import HealthCheck, Phase, settings
    from hypothesis_jsonschema import from_schema

    tally = Tally()
    valid = valid_bodies(urls)
    routes = body_routes(urls)
    missing = {(s, p) for s, p, _ in routes} - set(valid)
    if missing:
        raise AssertionError(f"routes without a valid body to mutate: {sorted(missing)}")
    hostile = hostile_values()
    cfg = settings(max_examples=examples, deadline=None, database=None, phases=[Phase.generate],
                   suppress_health_check=list(HealthCheck))

    with httpx.Client(timeout=30) as client:   # a hostile body is answered at once or not at all
        for service, path, schema in routes:
            before = tally.counts["requests"]
            fuzz_route(client, urls[service] + path, f"{service} {path}", from_schema(schema), valid[(service, path)],
                       hostile, cfg, seed, tally)
            log(f"{service} {path}: {tally.counts['requests'] - before} requests")
    for s in SERVICES:
        try:
            ok = httpx.get(urls[s] + "/readyz", timeout=30).status_code == 200
        except httpx.HTTPError:
            ok = False
        if not ok:
            tally.counts["dead"] += 1
            tally.problems.append(f"{s} does not answer /readyz after the run")
    return tally


def main(argv: list[str] | None = None) -> int:
    from tests.stack import running_stack

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--examples", type=int, default=500, help="bodies per route and kind (each sent twice)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp, running_stack(Path(tmp), {
            "CBF_CHECKPOINT": "fresh", "CBF_POLICY_PRESET": "tiny", "CBF_POINTS_PER_NODE": "32",
            "CBF_TORCH_THREADS": "1", "HF_HUB_OFFLINE": "1"}) as st:
        tally = run({s: st.s.url(s) for s in SERVICES}, args.examples, args.seed, log=print)
    for p in tally.problems[:50]:
        print("PROBLEM", p)
    print(tally.line())
    return 0 if not tally.problems else 1


if __name__ == "__main__":
    raise SystemExit(main())
