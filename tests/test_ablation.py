"""benchmarks/ablation.py: every row trained with one budget through bc.py, read back on a second run."""

import json

import pytest

from tests.conftest import load_benchmark


@pytest.fixture(scope="module")
def benchmark():
    return load_benchmark("ablation")


def test_bad_arguments_before_any_work(benchmark, tmp_path, capsys):
    with pytest.raises(SystemExit):
        benchmark.main(["--variants", "stc_src", "nope", "--runs", str(tmp_path / "runs")])
    assert "--variants ['nope']: expected some of" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        benchmark.main(["--steps", "0", "--runs", str(tmp_path / "runs")])
    # Hydra keeps a key's last value: a shared override of a key the rows set would replace it unseen (every row one
    # variant; another step count than the budget's hash and description say)
    for override, owner in (("compressor=none", "the rows (their variant)"), ("compressor.k=8", "the rows (their variant)"),
                            ("train.steps=100", "--steps"), ("+data.num_demos=3", "--demos")):
        with pytest.raises(SystemExit):
            benchmark.main(["--set", override, "--runs", str(tmp_path / "runs")])
        assert f"--set {override}: {override.split('=')[0].lstrip('+')} is set by {owner}, not by a shared override" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a quick look sets its own warm-up
        benchmark.main(["--steps", "10", "--set", "train.warmup_steps=5", "--runs", str(tmp_path / "runs")])
    assert "is set by --steps < 500 (a quick look)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        benchmark.main(["--set", "curriculum.first_steps_share", "--runs", str(tmp_path / "runs")])
    assert "expected KEY=VALUE overrides of the shared budget" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a compressor setting every row reads is the budget's: past the check (to --table-only's)
        benchmark.main(["--table-only", "--variants", "stc_src", "--set", "compressor.query_norm=true", "--runs", str(tmp_path / "runs")])
    assert "--table-only: rows ['stc_src'] of budget" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # re-reading a table never trains a row that did not finish
        benchmark.main(["--table-only", "--variants", "stc_src", "none", "--runs", str(tmp_path / "runs")])
    assert "--table-only: rows ['stc_src', 'none'] of budget" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow  # ~6 minutes: one task's demos, two variants trained 4 steps and evaluated on 2 phrasing sets, one on a second seed
def test_two_rows_then_resume_reads_them(benchmark, tmp_path, capsys):
    argv = ["--variants", "stc_src", "none", "--tasks", "PickBlueCube", "--demos", "1", "--steps", "4", "--episodes", "2",
            "--runs", str(tmp_path / "runs"), "--data", str(tmp_path / "data"), "--out", str(tmp_path / "ablation")]
    out = benchmark.main(argv)
    rows = {r["row"]: r for r in out["rows"]}
    assert sorted(rows) == ["none", "stc_src"]
    assert rows["stc_src"]["visual_tokens"] == 32 and rows["none"]["visual_tokens"] == 64
    assert rows["stc_src"]["paper_tmacs_per_chunk"] < 0.5 * rows["none"]["paper_tmacs_per_chunk"]
    assert rows["stc_src"]["heldout_success"] is not None and rows["stc_src"]["episodes_per_task"] == 2
    assert json.loads((tmp_path / "ablation.json").read_text())["rows"] == json.loads(json.dumps(out["rows"]))
    assert "| stc_src |" in (tmp_path / "ablation.md").read_text()
    again = benchmark.main(argv)  # finished rows are read, not retrained
    assert "finished earlier" in capsys.readouterr().out and again["rows"] == out["rows"]
    assert benchmark.main([*argv, "--table-only"])["rows"] == out["rows"]  # finished rows re-read under --table-only
    one = benchmark.main([*argv[:1], "none", *argv[3:]])  # --variants none alone: stc_src's row stays in the table
    assert [r["row"] for r in one["rows"]] == ["stc_src", "none"] and one["rows"] == out["rows"]
    assert json.loads((tmp_path / "ablation.json").read_text())["rows"] == json.loads(json.dumps(out["rows"]))
    budgets = list((tmp_path / "runs").iterdir())
    assert len(budgets) == 1 and sorted(p.name for p in budgets[0].iterdir()) == ["none", "stc_src"]
    # a second seed: seed 0's row read back, seed 1's trained in its own budget; the mean table holds both
    seeds = benchmark.main([*argv[:1], "stc_src", *argv[3:-1], str(tmp_path / "seeds"), "--seed", "0", "1"])
    assert len(list((tmp_path / "runs").iterdir())) == 2
    one, two = (json.loads((tmp_path / f"seeds-seed{seed}.json").read_text())["rows"][0] for seed in (0, 1))
    assert one == json.loads(json.dumps(rows["stc_src"]))
    (row,) = seeds["rows"]
    assert row["seeds"] == [0, 1] and row["per_seed"]["1"]["mean_success"] == two["mean_success"]
    assert row["mean_success"] == pytest.approx((one["mean_success"] + two["mean_success"]) / 2)
    assert (tmp_path / "seeds.png").is_file() and "| stc_src | 0, 1 |" in (tmp_path / "seeds.md").read_text()


def test_every_key_a_row_sets_is_refused_in_set(benchmark, tmp_path):
    """OWNED_KEYS (what --set may not give) covers every key of a row's own command, so the two cannot drift apart."""
    from argparse import Namespace

    args = Namespace(suite="ColorSuite", tasks=["PickBlueCube"], demos=1, steps=4, episodes=2, train_eval_episodes=0, seed=0,
                     data=tmp_path, text_encoder="all-minilm-l6-v2", set=[])
    own, quick = benchmark.row_overrides("stc_src", 16, 2, args, tmp_path)
    keys = {o.split("=")[0] for o in own}
    assert {k for k in keys if k not in benchmark.OWNED_KEYS and k.split(".")[0] != "compressor"} == set()
    assert len(quick) == 4 and not benchmark.row_overrides("stc_src", 16, 2, Namespace(**{**vars(args), "steps": 500}), tmp_path)[1]


def test_another_budget_never_reuses_rows(benchmark):
    import hashlib
    import json
    from argparse import Namespace

    budget = dict(suite="ColorSuite", tasks=None, demos=1, steps=4, episodes=50, train_eval_episodes=0, seed=0, text_encoder=None,
                  set=[])
    assert benchmark.budget_key(Namespace(**budget)) == benchmark.budget_key(Namespace(**budget))
    # rows measured before --text-encoder and --set existed keep their directory: neither field in the hash
    before = {k: v for k, v in budget.items() if k not in ("text_encoder", "set")}
    assert benchmark.budget_key(Namespace(**budget)) == hashlib.sha1(json.dumps(before, sort_keys=True).encode()).hexdigest()[:8]
    for change in (dict(steps=5), dict(demos=2), dict(tasks=["PickBlueCube"]), dict(seed=1), dict(text_encoder="all-minilm-l6-v2"),
                   dict(set=["curriculum.first_steps_share=0.5"])):
        assert benchmark.budget_key(Namespace(**{**budget, **change})) != benchmark.budget_key(Namespace(**budget)), change
    two = ["curriculum.first_steps_share=0.5", "optim.lr=1e-4"]  # the same overrides in another order: the same budget
    assert benchmark.budget_key(Namespace(**{**budget, "set": two})) == benchmark.budget_key(Namespace(**{**budget, "set": two[::-1]}))


def test_rows_of_other_invocations_stay_and_another_budget_is_refused(benchmark, tmp_path, capsys):
    """``--variants`` splits a table over invocations: each keeps the rows the others wrote; another budget's file is
    refused before any work, never overwritten."""
    earlier = [{"row": "none", "success": 0.1}, {"row": "stc_src-k8-w2", "success": 0.2}, {"row": "stc_src", "success": 0.3}]
    merged = benchmark.merge_rows(earlier, [{"row": "no_guidance", "success": 0.4}, {"row": "stc_src", "success": 0.5}])
    assert [(r["row"], r["success"]) for r in merged] == [("stc_src", 0.5), ("no_guidance", 0.4), ("none", 0.1), ("stc_src-k8-w2", 0.2)]
    out = tmp_path / "ablation.json"
    out.write_text(json.dumps({"budget": "12 demos over the suite", "budget_key": "0000abcd", "rows": earlier}))
    with pytest.raises(SystemExit):
        benchmark.main(["--variants", "none", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "ablation")])
    assert f"--out {out} holds the rows of another budget ('12 demos over the suite')" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists() and json.loads(out.read_text())["rows"] == earlier


def test_grasp_columns_separate_the_pick_from_the_choice_of_cube(benchmark):
    """The table's grasped column: the named cube's grasp rate (the pick tasks' is_grasped, the stack tasks' top cube)
    and another cube's, over the tasks that report both; push tasks grasp nothing and stay out."""
    tasks = {"PickRedCube": {"subgoal_rates": {"is_grasped": 0.2, "is_other_grasped": 0.4, "success": 0.1}},
             "StackRedOnYellow": {"subgoal_rates": {"is_cubeA_grasped": 0.6, "is_other_grasped": 0.0, "success": 0.0}},
             "PushBlueCube": {"subgoal_rates": {"success": 0.5}}}
    assert benchmark.grasp_rates(tasks) == pytest.approx({"named": 0.4, "other": 0.2})
    assert benchmark.grasp_rates({"PushBlueCube": tasks["PushBlueCube"]}) == {"named": None, "other": None}
    row = {"row": "stc_src", "success": {"PickRedCube": 0.1}, "mean_success": 0.1, "heldout_success": 0.05, "heldout_drop": 0.05,
           "instruction_top1": 0.5, "grasped": benchmark.grasp_rates(tasks), "visual_tokens": 32, "cpu_gmacs_per_chunk": 0.038,
           "paper_tmacs_per_chunk": 1.57, "latency_ms_per_chunk": 13.0}
    table = benchmark.markdown([row, {**row, "row": "none", "grasped": None}], "a budget")
    assert "| grasped: named / another |" in table
    assert "| 50% | 40% / 20% | 32 |" in table and "| 50% | - | 32 |" in table  # a row summarised before the column: "-"


def test_a_row_is_named_as_its_run_directory_and_table_row(benchmark, tmp_path, capsys):
    """--variants takes a sweep row by name (``stc_src-k16-w4``): one row of Table 3 without the whole sweep."""
    for variant, k, w in [("stc_src", 16, 2), ("stc_src", 16, 4), ("no_guidance", 8, 2), ("stc_src_film", 32, 8)]:
        assert benchmark.parse_row(benchmark.row_name(variant, k, w)) == (variant, k, w)
    for bad, message in (("stc_src-k16-w0", "k and w must be >= 1"), ("nope-k16-w4", "each alone or as <variant>-k<K>-w<W>")):
        with pytest.raises(SystemExit):
            benchmark.main(["--variants", bad, "--runs", str(tmp_path / "runs")])
        assert f"--variants ['{bad}']: " in (err := capsys.readouterr().err) and message in err
    assert not (tmp_path / "runs").exists()


def _row(name, mean, heldout, red, top1=None, wall=100.0):
    return {"row": name, "success": {"PickRedCube": red}, "mean_success": mean, "heldout_success": heldout,
            "heldout_drop": mean - heldout, "instruction_top1": top1, "grasped": {"named": mean, "other": 0.0},
            "visual_tokens": 32 if name != "none" else 64, "cpu_gmacs_per_chunk": 0.05, "paper_tmacs_per_chunk": 0.94,
            "latency_ms_per_chunk": 7.0, "seed": None, "run": f"runs/{name}", "wall_s": {"data": 1.0, "train": wall, "eval": 10.0}}


def test_rows_over_seeds_are_their_means_with_each_seed_beside(benchmark, tmp_path):
    """``--seed 0 1 2``: a row's figures are its seeds' means (a seed without a figure left out of it), each seed's
    success kept beside; a row one seed lacks is the mean of those that have it, and says which."""
    per_seed = {0: [_row("stc_src", 0.85, 0.67, 0.9, top1=0.96, wall=1800.0), _row("none", 0.2, 0.1, 0.3)],
                1: [_row("stc_src", 0.88, 0.76, 0.8, wall=3000.0)],
                2: [_row("stc_src", 0.90, 0.77, 0.7, top1=0.98, wall=1500.0)]}
    rows = {r["row"]: r for r in benchmark.mean_over_seeds(per_seed)}
    assert list(rows) == ["stc_src", "none"]  # the table's order
    stc = rows["stc_src"]
    assert stc["mean_success"] == pytest.approx(0.8767, abs=1e-4) and stc["heldout_success"] == pytest.approx(0.7333, abs=1e-4)
    assert stc["heldout_drop"] == pytest.approx(stc["mean_success"] - stc["heldout_success"])
    assert stc["success"]["PickRedCube"] == pytest.approx(0.8) and stc["instruction_top1"] == pytest.approx(0.97)
    assert stc["wall_s"]["train"] == pytest.approx(2100.0) and stc["grasped"]["named"] == pytest.approx(stc["mean_success"])
    assert stc["seeds"] == [0, 1, 2] and stc["per_seed"]["1"] == {"mean_success": 0.88, "heldout_success": 0.76}
    assert stc["visual_tokens"] == 32 and len(stc["run"]) == 3
    assert rows["none"]["seeds"] == [0] and rows["none"]["mean_success"] == 0.2
    table = benchmark.markdown(list(rows.values()), "a budget")
    assert "| row | seeds | PickRedCube |" in table
    assert "| stc_src | 0, 1, 2 | 80% | 88% (85% / 88% / 90%) | 73% (67% / 76% / 77%) | +14 |" in table
    assert "| none | 0 | 30% | 20% (20%) | 10% (10%) |" in table
    png = benchmark.plot_rows(list(rows.values()), "mean over seeds 0, 1, 2", tmp_path / "table.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| row | PickRedCube |" in benchmark.markdown(per_seed[0], "a budget")  # one seed's table: no seeds column


def test_several_seeds_check_every_seeds_table_before_any_work(benchmark, tmp_path, capsys):
    """Each seed is its own budget: a row of a later seed that --table-only cannot read, or another budget's file at
    the mean's --out, is refused before the first seed trains or reads anything."""
    argv = ["--variants", "stc_src", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "ablation")]
    seed1 = tmp_path / "runs" / f"budget-{benchmark.budget_key(_args(seed=1))}" / "stc_src"
    seed1.mkdir(parents=True)
    (seed1 / "results.json").write_text("{}")  # seed 1 finished, seed 0 not: seed 0 named
    with pytest.raises(SystemExit):
        benchmark.main([*argv, "--seed", "1", "0", "--table-only"])
    assert "--table-only: rows ['stc_src'] of budget" in (err := capsys.readouterr().err) and "(seed 0)" in err
    (tmp_path / "ablation.json").write_text(json.dumps({"budget": "another", "budget_key": "0000abcd", "rows": []}))
    with pytest.raises(SystemExit):
        benchmark.main([*argv, "--seed", "0", "1", "--steps", "4"])
    assert f"--out {tmp_path / 'ablation.json'} holds the rows of another budget ('another')" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == [seed1.parent.name]  # nothing trained
    assert not (tmp_path / "ablation-seed0.json").exists()


def _args(**change):
    from argparse import Namespace

    budget = dict(suite="ColorSuite", tasks=None, demos=900, steps=6000, episodes=50, train_eval_episodes=0, seed=0,
                  text_encoder=None, set=[])
    return Namespace(**{**budget, **change})


def test_a_compressor_key_every_row_must_take_is_checked_before_any_work(benchmark, tmp_path, capsys):
    """``--set compressor.<key>=...`` reaches every row's config: a row whose YAML lacks the key is refused at once,
    not when Hydra refuses it at that row's turn (a row lacking the key would otherwise fail only after the rows
    before it had trained). Every variant takes query_norm, the key the measured recipe sets."""
    runs = str(tmp_path / "runs")
    with pytest.raises(SystemExit):
        benchmark.main(["--variants", "stc_src", "stc_only", "--set", "compressor.hint_init=zero", "--runs", runs])
    assert "--set compressor.hint_init=zero: the rows ['stc_only'] have no compressor.hint_init" in capsys.readouterr().err
    for variant in benchmark.VARIANTS:
        assert "query_norm" in benchmark.compressor_keys(variant), variant
    with pytest.raises(SystemExit):  # past the check: to --table-only's refusal of rows never trained
        benchmark.main(["--table-only", "--variants", *benchmark.VARIANTS, "--set", "compressor.query_norm=true", "--runs", runs])
    assert "--table-only: rows" in capsys.readouterr().err and not (tmp_path / "runs").exists()
