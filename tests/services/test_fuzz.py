"""Schema fuzzing of every service of the real running stack (redis-server and five uvicorn
processes), in JSON and in msgpack: a bounded run here, a larger one with ``make fuzz``
(tests/fuzzing.py)."""

from tests.fuzzing import SERVICES, check, mutate, paths, run


def test_no_5xx_and_every_rejection_names_its_field(stack):
    tally = run({s: stack.s.url(s) for s in SERVICES}, examples=8, seed=0)
    assert not tally.problems, tally.problems[:20]
    c = tally.counts
    assert c["5xx"] == c["unnamed"] == c["timeouts"] == c["dead"] == c["valid_refused"] == 0
    assert c["valid_2xx"] == 16 and c["4xx"] > 100, c    # 8 routes' valid bodies, twice each; most mutations refused


def test_the_fuzzer_sees_what_it_looks_for():
    """A 5xx, a 4xx without an error body, and a 422 that names no field are each reported."""
    import httpx

    from tests.fuzzing import Tally

    t = Tally()
    for status, body in ((500, {"error": "x", "field": None}), (422, {"error": "bad", "field": None}),
                         (400, {"detail": "x"}), (422, {"error": "bad", "field": "observation.gripper"}), (200, {})):
        check(httpx.Response(status, json=body), "here", t)
    assert (t.counts["5xx"], t.counts["unnamed"], t.counts["2xx"], t.counts["4xx"]) == (1, 2, 1, 3)
    body = {"a": {"b": [1, 2]}, "c": 3}
    assert ("a", "b", 0) in paths(body)
    assert mutate(body, ("a", "b", 0), "replace", None) == {"a": {"b": [None, 2]}, "c": 3} and body["a"]["b"][0] == 1
    assert mutate(body, ("c",), "drop", None) == {"a": {"b": [1, 2]}}
    assert mutate(body, ("a",), "extra", 5)["unknown_field"] == 5
