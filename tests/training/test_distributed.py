"""The trainer under torchrun: two CPU processes (gloo) on one global batch train the same
weights, and log the same losses, as one process on that batch."""

import csv
import os
import subprocess
import sys

from safetensors.torch import load_file

from cbfocus.training.synthetic import make_dataset, task_config


def _train(args, out, nproc):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"] if nproc > 1 \
        else [sys.executable]
    cmd = [*launch, "-m", "cbfocus.training", *args, "--out", str(out)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return load_file(str(out / "train_state.safetensors"))


def test_two_processes_match_one(tmp_path):
    make_dataset(str(tmp_path / "data"), 3, True, task_config())
    args = ["--store", str(tmp_path / "data"), "--preset", "tiny", "--steps", "4", "--batch-size", "8",
            "--warmup-steps", "1", "--precision", "fp32", "--lr", "1e-3", "--log-every", "1"]
    one = _train(args, tmp_path / "one", 1)
    two = _train(args, tmp_path / "two", 2)
    start = _train([*args[:5], "0", *args[6:]], tmp_path / "start", 1)   # the initial weights
    nets = [k for k in one if k.startswith("net.")]
    assert nets and set(nets) == {k for k in two if k.startswith("net.")}

    def norm(a, b, keys):
        return float(sum(((a[k] - b[k]) ** 2).sum() for k in keys)) ** 0.5

    gap, moved = norm(one, two, nets), norm(one, start, nets)
    assert gap < 0.01 * moved, (gap, moved)   # the same run, up to float summation order
    emas = [k for k in one if k.startswith("ema.")]
    assert emas and norm(one, two, emas) < 0.01 * norm(one, start, emas)   # rank 0's EMA follows the same weights

    def losses(run):
        return [float(r["loss"]) for r in csv.DictReader(open(tmp_path / run / "loss.csv"))]

    assert len(losses("two")) == 4 and all(abs(a - b) < 1e-4 * max(1.0, a) for a, b in zip(losses("one"), losses("two")))


def test_two_processes_match_one_with_a_frozen_encoder(tmp_path):
    """``--freeze-encoder`` under torchrun: DDP wraps the denoiser alone; two processes train what
    one does, and the encoder stays the checkpoint's in both."""
    make_dataset(str(tmp_path / "data"), 3, True, task_config())
    args = ["--store", str(tmp_path / "data"), "--preset", "tiny", "--steps", "3", "--batch-size", "8",
            "--warmup-steps", "1", "--precision", "fp32", "--lr", "1e-3", "--log-every", "1"]
    _train(args, tmp_path / "base", 1)
    frozen = [*args, "--init-from", str(tmp_path / "base" / "checkpoint"), "--freeze-encoder"]
    one = _train(frozen, tmp_path / "one", 1)
    two = _train(frozen, tmp_path / "two", 2)
    init = load_file(str(tmp_path / "base" / "checkpoint" / "model.safetensors"))   # keys "net.<param>"
    encoder = [k for k in one if k.startswith(("net.node_encoder.", "net.gat."))]
    assert encoder and all((one[k] == init[k].float()).all() and (two[k] == one[k]).all() for k in encoder)
    trained = [k for k in one if k.startswith(("net.unet.", "net.text_proj."))]
    gap = float(sum(((one[k] - two[k]) ** 2).sum() for k in trained)) ** 0.5
    moved = float(sum(((one[k] - init[k].float()) ** 2).sum() for k in trained)) ** 0.5
    assert moved > 0 and gap < 0.01 * moved, (gap, moved)

    def losses(run):
        return [float(r["loss"]) for r in csv.DictReader(open(tmp_path / run / "loss.csv"))]

    assert len(losses("two")) == 3 and all(abs(a - b) < 1e-4 * max(1.0, a) for a, b in zip(losses("one"), losses("two")))
