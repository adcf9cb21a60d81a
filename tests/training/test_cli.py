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
