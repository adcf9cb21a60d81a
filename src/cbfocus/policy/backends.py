"""Inference backends: the same three calls in torch and in ONNX Runtime.

* ``encode_graphs(points, node_mask, roles, edges, state_n) -> (B, G)``
* ``text_part(text_emb (B, Dt)) -> (B, K)``: the text's share of the FiLM conditioning (once per
  sub-goal text; the policy caches it)
* ``cond_cache(graph_feat (B, To, G), state_n (B, To, S), text_part (B, K)) -> (B, K)``
* ``denoise(sample (B, H, A), timestep (B,), cache (B, K)) -> (B, H, A)``: the noise or the clean
  chunk, as the config's ``prediction_type`` says. The diffusion step's share of the FiLM
  conditioning is a table over the training timesteps (computed once, saved next to the ONNX
  graphs), so each step runs only the convolutions.

A checkpoint's ONNX export is made on first use (:func:`checkpoint_onnx_dir`) into the cache
folder, ``$CBF_CACHE/onnx/<checkpoint_id>/``, never into the checkpoint folder (it may be
read-only).
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file as np_load_file
from safetensors.torch import save_file

from cbfocus.config import PolicyConfig
from cbfocus.graph.tensors import NUM_RELATIONS
from cbfocus.policy.checkpoint import Checkpoint, CheckpointError, build_net

GRAPH_ONNX, TEXT_ONNX, COND_ONNX, DENOISER_ONNX = "graph_encoder.onnx", "text_part.onnx", "cond.onnx", "denoiser.onnx"
STEP_TABLE = "step_film.safetensors"
ONNX_FILES = (GRAPH_ONNX, TEXT_ONNX, COND_ONNX, DENOISER_ONNX, STEP_TABLE)
EXPORT_VERSION = 3  # bumped when the exported graphs change; a folder stamped otherwise is exported again
STAMP = "checkpoint_id"  # in an export folder: "<checkpoint_id> export-v<EXPORT_VERSION>"


class TorchBackend:
    name = "torch"

    def __init__(self, net: torch.nn.Module, device: str = "cpu") -> None:
        self.net = net.eval().to(device)
        self.device = torch.device(device)
        with torch.inference_mode():
            self.cond_weights = self.net.cond_weights()
            self.step_table = step_table(self.net)

    def _t(self, a: np.ndarray, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(a, device=self.device).to(dtype)

    @torch.inference_mode()
    def encode_graphs(self, points, node_mask, roles, edges, state_n) -> np.ndarray:
        f = self.net.encode_graph(self._t(points), self._t(node_mask, torch.bool), self._t(roles, torch.long),
                                  self._t(edges), self._t(state_n))
        return f.float().cpu().numpy()

    @torch.inference_mode()
    def text_part(self, text_emb) -> torch.Tensor:
        return self.net.text_part(self._t(text_emb), self.cond_weights)

    @torch.inference_mode()
    def cond_cache(self, graph_feat, state_n, text_part) -> torch.Tensor:
        return self.net.obs_cond_cache(self._t(graph_feat), self._t(state_n), self._t(text_part), self.cond_weights)

    @torch.inference_mode()
    def denoise(self, sample: torch.Tensor, timestep: torch.Tensor, cache) -> torch.Tensor:
        film = cache + self.step_table[timestep.to(self.device)]
        return self.net.unet.denoise_film(sample.to(self.device), film)


class OnnxBackend:
    name = "onnx"

    def __init__(self, onnx_dir: str | os.PathLike, threads: int = 1) -> None:
        """``threads``: ONNX Runtime intra-op threads. One is fastest for these small graphs
        (measured in bench/policy_latency.py): the calls run in the caller's thread, and no
        spinning pool competes with torch's scheduler steps between denoiser calls."""
        import onnxruntime as ort

        d = Path(onnx_dir)
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        missing = [f for f in ONNX_FILES if not (d / f).is_file()]
        if missing:
            raise FileNotFoundError(f"ONNX folder {str(d)!r} lacks {missing}; export it with cbfocus.policy.backends.export_onnx")
        prov = ["CPUExecutionProvider"]
        self.graph = ort.InferenceSession(str(d / GRAPH_ONNX), so, providers=prov)
        self.text = ort.InferenceSession(str(d / TEXT_ONNX), so, providers=prov)
        self.cond = ort.InferenceSession(str(d / COND_ONNX), so, providers=prov)
        self.den = ort.InferenceSession(str(d / DENOISER_ONNX), so, providers=prov)
        # the exporter drops unused inputs (e.g. roles without a role embedding)
        self.graph_inputs = {i.name for i in self.graph.get_inputs()}
        self.step_table = np_load_file(str(d / STEP_TABLE))["step_film"]

    def encode_graphs(self, points, node_mask, roles, edges, state_n) -> np.ndarray:
        feed = {"points": np.asarray(points, np.float32), "node_mask": np.asarray(node_mask, bool),
                "roles": np.asarray(roles, np.int64), "edges": np.asarray(edges, np.float32),
                "state": np.asarray(state_n, np.float32)}
        return self.graph.run(None, {k: v for k, v in feed.items() if k in self.graph_inputs})[0]

    def text_part(self, text_emb) -> np.ndarray:
        return self.text.run(None, {"text_emb": np.asarray(text_emb, np.float32)})[0]

    def cond_cache(self, graph_feat, state_n, text_part) -> np.ndarray:
        return self.cond.run(None, {"graph_feat": np.asarray(graph_feat, np.float32),
                                    "state": np.asarray(state_n, np.float32),
                                    "text_part": np.asarray(text_part, np.float32)})[0]

    def denoise(self, sample: torch.Tensor, timestep: torch.Tensor, cache) -> torch.Tensor:
        film = cache + self.step_table[timestep.cpu().numpy()]
        out = self.den.run(None, {"sample": sample.cpu().numpy().astype(np.float32), "film": film})[0]
        return torch.from_numpy(out)


class _GraphModule(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, points, node_mask, roles, edges, state):
        return self.net.encode_graph(points, node_mask, roles, edges, state)


class _TextModule(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, text_emb):
        return self.net.text_part(text_emb)


class _CondModule(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, graph_feat, state, text_part):
        return self.net.obs_cond_cache(graph_feat, state, text_part)


class _DenoiseModule(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, sample, film):
        return self.net.unet.denoise_film(sample, film)


def step_table(net: torch.nn.Module) -> torch.Tensor:
    """(num_train_timesteps, K): the diffusion step's share of the FiLM for every timestep."""
    with torch.no_grad():
        return net.unet.step_film(torch.arange(net.cfg.diffusion.num_train_timesteps))


def export_onnx(net: torch.nn.Module, cfg: PolicyConfig, out_dir: str | os.PathLike, opset: int = 17) -> Path:
    """Export the graph encoder, the two conditioning parts and the denoiser to ``out_dir``."""
    import warnings

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    net = net.eval().cpu()
    B, N, P, R = 2, cfg.gat.max_nodes, cfg.points_per_node, NUM_RELATIONS
    To, S, A, H = cfg.n_obs_steps, cfg.state_dim, cfg.action_dim, cfg.horizon
    mask = torch.zeros(B, N, dtype=torch.bool)
    mask[:, :3] = True
    g_args = (torch.randn(B, N, P, 3), mask, torch.zeros(B, N, dtype=torch.long), torch.zeros(B, N, N, R), torch.randn(B, S))
    gfeat = torch.randn(B, To, cfg.gat.out_dim)
    t_args = (torch.randn(B, cfg.text.embed_dim),)
    with torch.no_grad():
        tpart = net.text_part(*t_args)
    c_args = (gfeat, torch.randn(B, To, S), tpart)
    with torch.no_grad():
        cache = net.obs_cond_cache(*c_args)
    table = step_table(net)
    save_file({"step_film": table.contiguous()}, str(out / STEP_TABLE))
    d_args = (torch.randn(B, H, A), cache + table[10])
    specs = [
        (_GraphModule(net), g_args, GRAPH_ONNX, ["points", "node_mask", "roles", "edges", "state"],
         {"points": {0: "b", 1: "n"}, "node_mask": {0: "b", 1: "n"}, "roles": {0: "b", 1: "n"},
          "edges": {0: "b", 1: "n", 2: "n"}, "state": {0: "b"}, "feature": {0: "b"}}, ["feature"]),
        (_TextModule(net), t_args, TEXT_ONNX, ["text_emb"], {"text_emb": {0: "b"}, "text_part": {0: "b"}},
         ["text_part"]),
        (_CondModule(net), c_args, COND_ONNX, ["graph_feat", "state", "text_part"],
         {"graph_feat": {0: "b"}, "state": {0: "b"}, "text_part": {0: "b"}, "cache": {0: "b"}}, ["cache"]),
        (_DenoiseModule(net), d_args, DENOISER_ONNX, ["sample", "film"],
         {"sample": {0: "b"}, "film": {0: "b"}, "output": {0: "b"}}, ["output"]),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for mod, args, fname, inames, axes, onames in specs:
            torch.onnx.export(mod, args, str(out / fname), input_names=inames, output_names=onames,
                              dynamic_axes=axes, opset_version=opset, dynamo=False)
    return out


def cache_dir() -> Path:
    """The project's cache folder: ``CBF_CACHE``, default ``.cache`` in the checkout. It is the
    same folder as ``cbfocus.sim.setup.cache_dir()``, which the policy package does not import
    (``cbfocus.sim`` pulls in ManiSkill)."""
    return Path(os.environ.get("CBF_CACHE", Path(__file__).resolve().parents[3] / ".cache"))


def _stamp(d: Path) -> str | None:
    try:
        return (d / STAMP).read_text().strip()
    except OSError:
        return None


def checkpoint_onnx_dir(ck: Checkpoint, onnx_dir: str | os.PathLike | None = None) -> Path:
    """The folder of the ONNX export of ``ck``, exported first if it is missing or stale (other
    weights, other ``EXPORT_VERSION``). Without ``onnx_dir``: an up-to-date ``onnx/`` inside the
    checkpoint folder is used as it is (read only), and otherwise the export lives in
    ``cache_dir() / "onnx" / <checkpoint_id>``; nothing is ever written into the checkpoint
    folder. The export is written into a temporary folder beside the target and renamed into
    place, so processes loading the same checkpoint at once do not see half-written files."""
    want = f"{ck.checkpoint_id} export-v{EXPORT_VERSION}"
    if onnx_dir is None:
        if ck.path is not None and _stamp(ck.path / "onnx") == want:
            return ck.path / "onnx"
        if not re.fullmatch(r"[0-9A-Za-z][0-9A-Za-z_.-]*", ck.checkpoint_id):
            raise CheckpointError(f"checkpoint id {ck.checkpoint_id!r} is not a plain file name")
        onnx_dir = cache_dir() / "onnx" / ck.checkpoint_id
    d = Path(onnx_dir)
    if _stamp(d) == want:
        return d
    d.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{d.name}-", dir=d.parent))
    try:
        os.chmod(tmp, 0o755)  # mkdtemp makes it private
        export_onnx(build_net(ck), ck.config, tmp)
        (tmp / STAMP).write_text(want)
        _install(tmp, d, want)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # gone already once installed
    return d


def _install(tmp: Path, d: Path, want: str) -> None:
    """Rename the finished export ``tmp`` to ``d``. A ``d`` holding an older export is replaced,
    one that another process has just installed with the same stamp is kept, and any other
    non-empty folder is left alone (an error)."""
    err: OSError | None = None
    for _ in range(3):
        try:
            tmp.rename(d)
            return
        except OSError as exc:  # d exists and is not empty
            err = exc
        stamp = _stamp(d)
        if stamp == want:  # another process installed the same export first
            return
        if stamp is None and d.exists():
            raise FileExistsError(f"{str(d)!r} exists and is not an ONNX export folder; not replacing it") from err
        old = d.with_name(f".old-{d.name}-{os.getpid()}")
        try:
            d.rename(old)
        except FileNotFoundError:  # another process moved it away first
            continue
        shutil.rmtree(old, ignore_errors=True)
    raise OSError(f"could not install the ONNX export into {str(d)!r}") from err
