"""Batched prediction for serving: several episodes' chunks in one pass of the networks are the
chunks each gets alone (ONNX Runtime and torch), and the micro-batcher gathers concurrent calls
from threads into batches, a bad call failing alone."""

import dataclasses
import threading
import time

import numpy as np
import pytest
import torch

from cbfocus.config import preset
from cbfocus.models.policy_net import FocusPolicyNet
from cbfocus.policy.backends import OnnxBackend, TorchBackend, export_onnx
from cbfocus.policy.batching import MicroBatcher
from cbfocus.policy.normalizer import PolicyNormalizer
from cbfocus.policy.policy import ChunkRequest, FocusPolicy, PolicyInputError

TEXTS = ("stack the purple cube", "put the red cube into the bin", "push the cube past the obstacle")


@pytest.fixture(scope="module")
def policies(tmp_path_factory, minilm):
    torch.manual_seed(0)
    cfg = preset("tiny")
    net = FocusPolicyNet(cfg).eval()
    rng = np.random.default_rng(0)
    norm = PolicyNormalizer.fit(rng.normal(size=(100, 9)), rng.uniform(-2, 3, size=(100, 8)))
    d = export_onnx(net, cfg, tmp_path_factory.mktemp("onnx"))
    return {"torch": FocusPolicy(cfg, norm, TorchBackend(net), minilm),
            "onnx": FocusPolicy(cfg, norm, OnnxBackend(d), minilm)}


def requests(cfg, n, rng, sampler=None, steps=None):
    out = []
    for i in range(n):
        t = 1 + i % cfg.n_obs_steps   # histories of both lengths
        out.append(ChunkRequest(rng.normal(size=(t, cfg.gat.out_dim)).astype(np.float32),
                                rng.normal(size=(t, cfg.state_dim)).astype(np.float32), TEXTS[i % len(TEXTS)],
                                sampler, steps, seed=100 + i))
    return out


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_a_batch_gives_each_request_its_own_chunk(policies, backend, rng):
    pol = policies[backend]
    reqs = requests(pol.cfg, 7, rng)
    # two requests of another sampler in the same call: their own groups (DDPM one at a time)
    reqs += requests(pol.cfg, 2, rng, sampler="ddpm", steps=5) + requests(pol.cfg, 2, rng, sampler="ddim", steps=4)
    batch = pol.predict_many(reqs)
    for r, chunk in zip(reqs, batch):
        alone = pol.predict_from_features(r.features, r.states, r.text, r.sampler, r.steps, r.seed)
        np.testing.assert_allclose(chunk.actions, alone.actions, atol=1e-5)
        np.testing.assert_array_equal(chunk.executable, chunk.actions[pol.cfg.n_obs_steps - 1:][:pol.cfg.n_action_steps])
        assert (chunk.sampler, chunk.steps) == (alone.sampler, alone.steps)
    assert [c.timings_ms["batch"] for c in batch] == [7.0] * 7 + [1.0, 1.0] + [2.0, 2.0]
    # the seed decides: the same request again gives the same chunk, another seed another one
    again = pol.predict_many([reqs[0], dataclasses.replace(reqs[0], seed=7)])
    np.testing.assert_allclose(again[0].actions, batch[0].actions, atol=1e-5)
    assert np.abs(again[1].actions - batch[0].actions).max() > 1e-3


def test_a_bad_request_is_named(policies, rng):
    pol = policies["onnx"]
    good = requests(pol.cfg, 1, rng)[0]
    bad = ChunkRequest(good.features[:, :3], good.states, good.text)
    with pytest.raises(PolicyInputError, match="features must have shape"):
        pol.predict_many([good, bad])
    with pytest.raises(PolicyInputError, match="sub-goal text"):
        pol.predict_many([ChunkRequest(good.features, good.states, " ")])


def test_the_batcher_gathers_concurrent_calls_and_a_bad_one_fails_alone(policies, rng):
    pol = policies["onnx"]
    reqs = requests(pol.cfg, 8, rng)
    reqs[5] = ChunkRequest(reqs[5].features, reqs[5].states, "")          # a bad call among them
    gate, sizes = threading.Event(), []

    def many(items):
        sizes.append(len(items))
        if len(sizes) == 1:
            gate.wait()        # the first batch holds the batch thread while the others queue
        return pol.predict_many(items)

    b = MicroBatcher(many, max_batch=16, name="test")
    results, errors = {}, {}

    def call(i):
        try:
            results[i] = b(reqs[i])
        except PolicyInputError as exc:
            errors[i] = exc

    first = threading.Thread(target=call, args=(0,))
    first.start()
    while not sizes:                       # the first call is in its batch
        time.sleep(0.001)
    rest = [threading.Thread(target=call, args=(i,)) for i in range(1, 8)]
    for th in rest:
        th.start()
    while b._q.qsize() < 7:                # the seven others queued behind it
        time.sleep(0.001)
    gate.set()
    for th in [first, *rest]:
        th.join()
    # one batch of one, then the seven together; that batch raised (the bad call), so its calls ran alone
    assert sizes[:2] == [1, 7] and sizes[2:] == [1] * 7
    assert set(errors) == {5} and set(results) == set(range(8)) - {5}
    for i, chunk in results.items():
        r = reqs[i]
        alone = pol.predict_from_features(r.features, r.states, r.text, seed=r.seed)
        np.testing.assert_allclose(chunk.actions, alone.actions, atol=1e-5)
    assert (b.batches, b.calls, b.mean_batch) == (2, 8, 4.0)   # the calls run alone again are not counted


def test_serve_batched_routes_predictions_through_the_batcher(policies, rng):
    pol = policies["onnx"]
    r = requests(pol.cfg, 1, rng)[0]
    alone = pol.predict_from_features(r.features, r.states, r.text, seed=r.seed)
    try:
        pol.serve_batched(4)
        got = pol.predict_from_features(r.features, r.states, r.text, seed=r.seed)
        assert pol.batcher is not None and pol.batcher.calls == 1
        np.testing.assert_allclose(got.actions, alone.actions, atol=1e-6)
    finally:
        pol.serve_batched(1)
    assert pol.batcher is None
    with pytest.raises(ValueError):
        MicroBatcher(pol.predict_many, max_batch=0)
