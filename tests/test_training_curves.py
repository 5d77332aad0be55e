"""benchmarks/training_curves.py on a real run's logs: as training writes them, and its history.csv at the end."""

import csv

import pytest

from crl.loggers import make_logger
from crl.training import write_history_csv
from tests.conftest import load_benchmark
from tests.training.test_loop import make_trainer


def test_a_stopped_run_and_a_finished_one_are_drawn_from_their_logs(smoke_cache, tmp_path, capsys):
    benchmark = load_benchmark("training_curves")
    run = tmp_path / "run"
    logger = make_logger("csv", run, exp_name="run")
    trainer = make_trainer(smoke_cache, run, steps=6, log_every=2)
    trainer.logger = logger
    trainer.run()
    logger.close()
    # stopped before history.csv: the CSV logger's files, as written during training
    curves = benchmark.main([
        "--run", f"stopped, early={run}", "--metric", "loss_bc", "grad_norm", "instruction_effect", "--output", str(tmp_path / "a")])
    assert [step for step, _ in curves["stopped, early"]["loss_bc"]] == [2, 4, 6]
    assert all(value > 0 for _, value in curves["stopped, early"]["grad_norm"])
    assert "stopped, early: nothing logged for ['instruction_effect']" in capsys.readouterr().out  # one instruction
    rows = list(csv.reader((tmp_path / "a.csv").open()))
    assert rows[0] == ["run", "metric", "step", "value"] and rows[1][:3] == ["stopped, early", "loss_bc", "2"]
    assert (tmp_path / "a.png").stat().st_size > 0
    # finished: history.csv, cut at --until
    write_history_csv(trainer.history, run / "history.csv")
    curves = benchmark.main(["--run", f"done={run}", "--until", "4", "--output", str(tmp_path / "b-lr0.5")])
    assert [step for step, _ in curves["done"]["loss_bc"]] == [2, 4]
    assert (tmp_path / "b-lr0.5.png").exists() and (tmp_path / "b-lr0.5.csv").exists()  # a dotted stem keeps its dots
    with pytest.raises(SystemExit):
        benchmark.main(["--run", str(run)])  # no label
    assert "expected LABEL=DIR" in capsys.readouterr().err
