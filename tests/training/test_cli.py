from cbfocus.policy.checkpoint import load_checkpoint
from cbfocus.training.__main__ import main
from cbfocus.training.synthetic import make_dataset, task_config


def test_train_cli_writes_a_checkpoint(tmp_path, capsys):
    make_dataset(str(tmp_path / "data"), 3, True, task_config())
    assert main(["--store", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--preset", "tiny",
                 "--steps", "3", "--batch-size", "4"]) == 0
    ck = load_checkpoint(tmp_path / "run" / "checkpoint")
    assert ck.config.state_dim == 3 and ck.meta["step"] == 3
    assert "checkpoint:" in capsys.readouterr().out


def test_a_fine_tune_keeps_the_film_of_the_policy_it_starts_from(tmp_path):
    """``--cond-rank`` and ``--step-embed-dim`` build the low-rank FiLM; a fine-tune from such a
    policy (``--init-from``) keeps them without being told, and a bad width is a usage error."""
    import pytest

    make_dataset(str(tmp_path / "data"), 3, True, task_config())
    base = ["--store", str(tmp_path / "data"), "--preset", "tiny", "--steps", "2", "--batch-size", "4"]
    assert main([*base, "--out", str(tmp_path / "low"), "--cond-rank", "8", "--step-embed-dim", "16"]) == 0
    low = load_checkpoint(tmp_path / "low" / "checkpoint")
    assert (low.config.unet.cond_rank, low.config.unet.diffusion_step_embed_dim) == (8, 16)
    assert main([*base, "--out", str(tmp_path / "tuned"), "--init-from", str(tmp_path / "low" / "checkpoint")]) == 0
    tuned = load_checkpoint(tmp_path / "tuned" / "checkpoint")
    assert tuned.config.unet == low.config.unet
    with pytest.raises(SystemExit):
        main([*base, "--out", str(tmp_path / "odd"), "--step-embed-dim", "15"])


def test_a_fine_tune_can_keep_the_normalizer_of_the_policy_it_starts_from(tmp_path):
    """``--keep-normalizer``: the fine-tune's state and action scaling are its start's, not fitted
    on a store whose range is wider (here, states scaled up); without it they are refitted."""
    import numpy as np
    import pytest
    import zarr

    make_dataset(str(tmp_path / "data"), 3, True, task_config())
    base = ["--preset", "tiny", "--steps", "2", "--batch-size", "4"]
    assert main(["--store", str(tmp_path / "data"), "--out", str(tmp_path / "base"), *base]) == 0
    start = load_checkpoint(tmp_path / "base" / "checkpoint")
    root = zarr.open(str(tmp_path / "data"), mode="r+")
    root["state"][:] = np.asarray(root["state"][:]) * 3.0            # a wider store
    init = ["--init-from", str(tmp_path / "base" / "checkpoint")]
    assert main(["--store", str(tmp_path / "data"), "--out", str(tmp_path / "kept"), *base, *init,
                 "--keep-normalizer"]) == 0
    assert main(["--store", str(tmp_path / "data"), "--out", str(tmp_path / "refit"), *base, *init]) == 0
    kept, refit = (load_checkpoint(tmp_path / n / "checkpoint") for n in ("kept", "refit"))
    np.testing.assert_array_equal(kept.normalizer.state.hi, start.normalizer.state.hi)
    np.testing.assert_array_equal(kept.normalizer.action.hi, start.normalizer.action.hi)
    assert not np.allclose(refit.normalizer.state.hi, start.normalizer.state.hi)
    assert kept.meta["init_from"]["kept_normalizer"] and not refit.meta["init_from"]["kept_normalizer"]
    with pytest.raises(SystemExit):
        main(["--store", str(tmp_path / "data"), "--out", str(tmp_path / "alone"), *base, "--keep-normalizer"])


def test_the_graph_encoder_ablations_train_and_resume_only_as_they_began(tmp_path):
    """``--graph-encoder concat`` (no GNN) and ``--no-relations`` (no edges) train checkpoints
    that say so; a fine-tune keeps its start's graph encoder, and a state is resumed only with
    the setting it was trained with."""
    import pytest

    make_dataset(str(tmp_path / "data"), 3, True, task_config())
    base = ["--store", str(tmp_path / "data"), "--preset", "tiny", "--batch-size", "4"]
    assert main([*base, "--steps", "2", "--out", str(tmp_path / "concat"), "--graph-encoder", "concat"]) == 0
    assert main([*base, "--steps", "2", "--out", str(tmp_path / "plain"), "--no-relations"]) == 0
    concat, plain = (load_checkpoint(tmp_path / n / "checkpoint").config.gat for n in ("concat", "plain"))
    assert (concat.encoder, concat.relations) == ("concat", True)
    assert (plain.encoder, plain.relations) == ("gat", False)
    assert main([*base, "--steps", "2", "--out", str(tmp_path / "tuned"),
                 "--init-from", str(tmp_path / "plain" / "checkpoint")]) == 0
    assert load_checkpoint(tmp_path / "tuned" / "checkpoint").config.gat.relations is False
    # a state trained without relations is not resumed with them
    assert main([*base, "--steps", "4", "--stop-at", "1", "--out", str(tmp_path / "half"), "--no-relations"]) == 0
    with pytest.raises(SystemExit):
        main([*base, "--steps", "4", "--out", str(tmp_path / "half")])
