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
