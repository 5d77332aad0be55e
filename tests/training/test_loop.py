"""The training loop, as behaviour cloning composes it, on a real (tiny) expert dataset: the loss falls,
the callbacks fire where they should, checkpoints resume exactly."""

from pathlib import Path

import pytest
import torch

from crl import keys
from crl.data.dataset import load_demo_dataset
from crl.envs import get_task
from crl.modules import CompressorVLAPolicy
from crl.modules.factory import load_config_group, policy_from_config
from crl.checkpoint import TRAINER_STATE
from crl.training import (Callback, Collection, CurriculumConfig, InstructionCheck, KeepPolicy, TrainConfig,
                          behaviour_cloning_trainer, instruction_effect, module_grad_norms, paper_schedule, random_shift)

CURRICULUM = set(CurriculumConfig.__dataclass_fields__)


def make_trainer(cache, run_dir, *, compressor=None, task="PickCube", tasks=None, device="cpu", instructions=None, **cfg):
    """A behaviour-cloning loop on the smoke demos (no in-training evaluation); ``instructions``: the demos given these
    in turn (a multi-instruction dataset); curriculum.* fields go to its CurriculumConfig, the rest to TrainConfig."""
    torch.manual_seed(0)
    dataset = load_demo_dataset(cache, chunk_size=8, proprio=get_task("PickCube").proprio)
    if instructions is not None:
        dataset.instructions = list(instructions)
        dataset.data[keys.INSTRUCTION_ID_KEY] = dataset.data["episode"] % len(instructions)
    policy = policy_from_config(load_config_group("model", "cpu"), {**load_config_group("compressor", "stc_src"), **(compressor or {})},
                                action_dim=4, proprio_dim=dataset.data[keys.STATE_KEY].shape[-1], proprio=dataset.meta["proprio"])
    defaults = dict(steps=40, batch_size=8, warmup_steps=5, eval_every=10_000, checkpoint_every=10_000, log_every=10)
    curriculum = CurriculumConfig(**{k: v for k, v in cfg.items() if k in CURRICULUM})
    train = TrainConfig(**{**defaults, **{k: v for k, v in cfg.items() if k not in CURRICULUM}})
    trainer = behaviour_cloning_trainer(policy, dataset, train, run_dir=run_dir, task=task, tasks=tasks, device=device,
                                        curriculum=curriculum)
    trainer.dataset = dataset  # for the tests' convenience: the rows it trains on
    return trainer


def loss_of(trainer) -> float:
    """One update; its ``loss_bc``."""
    return trainer.train_step()["loss_bc"]


class TestBehaviourCloningLoop:
    @pytest.mark.slow  # 37 s (test_overfits_a_fixed_batch keeps learning in the fast tier)
    def test_loss_falls_on_a_small_dataset(self, smoke_cache, tmp_path):
        trainer = make_trainer(smoke_cache, tmp_path, batch_size=32, random_shift=0, lr=1e-3, steps=150)
        losses = [loss_of(trainer) for _ in range(120)]
        assert sum(losses[-10:]) / 10 < 0.6 * sum(losses[:10]) / 10, losses[::5]

    def test_log_rows_carry_the_gradient_norm_before_clipping_and_per_module(self, smoke_cache, tmp_path):
        trainer = make_trainer(smoke_cache, tmp_path, steps=4, log_every=2, grad_clip=1e-4)
        trainer.run()
        rows = [row for row in trainer.history if "loss_bc" in row]
        assert [row["step"] for row in rows] == [2, 4]
        for row in rows:
            assert row["grad_norm"] > 1e-3  # the norm clipping scaled down, not the clipped 1e-4
            modules = {name.removeprefix("grad_norm."): value for name, value in row.items() if name.startswith("grad_norm.")}
            assert {"compressor.stc", "compressor.src", "language_model", "vision_tower", "action_head"} <= set(modules)
            assert all(value > 0 for value in modules.values()), modules
        # one backward: the modules' norms make up the global one, every trainable parameter counted once
        batch = trainer.sampler.sample()
        batch.set_non_tensor(keys.INSTRUCTION_KEY, trainer.dataset.instruction)
        trainer.optimizer.zero_grad()
        trainer.losses[0](batch)["loss_bc"].backward()
        params = [p for group in trainer.optimizer.param_groups for p in group["params"]]
        total = float(torch.nn.utils.clip_grad_norm_(params, float("inf")))
        parts = module_grad_norms(trainer.policy.model)
        assert sum(v**2 for v in parts.values()) ** 0.5 == pytest.approx(total, rel=1e-4)

    def test_instruction_effect_is_the_chunk_change_under_another_rows_words(self, smoke_cache, tmp_path):
        from tensordict import NonTensorStack

        trainer = make_trainer(smoke_cache, tmp_path)
        batch = trainer.sampler.sample()
        batch.set_non_tensor(keys.INSTRUCTION_KEY, trainer.dataset.instruction)
        assert instruction_effect(trainer.policy, batch) is None  # one instruction: nothing to compare
        texts = ["pick up the red cube", "pick up the blue cube"] * (batch.shape[0] // 2)
        batch.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(texts))
        effect = instruction_effect(trainer.policy, batch)
        assert effect is not None and effect > 0  # a random policy's chunk moves with the words
        assert trainer.policy.training  # the measure leaves the mode it found
        # a batch without frames (visual-token rows) is not the policy's input: no measure
        assert instruction_effect(trainer.policy, batch.exclude(*trainer.policy.in_keys[:1])) is None
        trainer.run()
        assert all("instruction_effect" not in row for row in trainer.history)  # one-instruction rows log none

    def test_state_effects_is_the_chunk_change_under_another_rows_proprio_entry(self, smoke_cache, tmp_path):
        """Per proprio entry (the dataset's ``state_columns``), the chunk change when rows swap that entry's values."""
        from crl.training import state_effects

        trainer = make_trainer(smoke_cache, tmp_path, steps=2, log_every=2)
        columns = trainer.dataset.meta["state_columns"]
        width = trainer.dataset.data[keys.STATE_KEY].shape[-1]
        assert list(columns) == ["qpos", "is_grasped", "tcp_pose", "goal_pos"]  # PickCube's proprio, in the state's order
        assert sorted(c for cols in columns.values() for c in cols) == list(range(width))
        assert [len(columns[n]) for n in ("qpos", "is_grasped", "tcp_pose", "goal_pos")] == [9, 1, 7, 3]
        batch = trainer.sampler.sample()
        batch.set_non_tensor(keys.INSTRUCTION_KEY, trainer.dataset.instruction)
        state = batch.get(keys.STATE_KEY).clone()
        state[:, columns["tcp_pose"]] = state[0, columns["tcp_pose"]]  # one value in every row: nothing to swap
        batch.set(keys.STATE_KEY, state)
        effects = state_effects(trainer.policy, batch, columns)
        assert "tcp_pose" not in effects and effects["qpos"] > 0 and effects["goal_pos"] > 0, effects  # a random policy reads all
        assert trainer.policy.training
        assert state_effects(trainer.policy, batch.exclude(keys.STATE_KEY), columns) == {}  # not the policy's input
        trainer.run()
        rows = [row for row in trainer.history if "loss_bc" in row]
        assert all({"state_effect.qpos", "state_effect.goal_pos"} <= set(row) for row in rows), rows

    def test_instruction_check_warns_while_the_words_are_ignored(self, smoke_cache, tmp_path, capsys):
        trainer = make_trainer(smoke_cache, tmp_path, steps=30, log_every=10, instruction_check_at=15)
        check = next(c for c in trainer.callbacks if isinstance(c, InstructionCheck))
        assert check.check(trainer) is None  # nothing measured: no verdict
        trainer.history += [{"step": s, "instruction_effect": 0.01} for s in (10, 20)]
        assert check.check(trainer) is False
        assert "still ignores the instruction (instruction_effect 0.010" in capsys.readouterr().out
        trainer.history += [{"step": s, "instruction_effect": 0.3} for s in (30, 40, 50)]
        assert check.check(trainer) is True  # the last five rows' mean, 0.184
        assert [row["instruction_check"] for row in trainer.history if "instruction_check" in row] == [0.0, 1.0]
        calls = []
        check.check = lambda trainer: calls.append(trainer.step)
        trainer.run()
        assert calls == [20]  # the first log row at or past step 15
        with pytest.raises(ValueError, match="instruction_check_at=31 must be in"):
            CurriculumConfig(instruction_check_at=31).check(30)

    def test_each_row_reaches_the_policy_with_its_own_instruction(self, smoke_cache, tmp_path):
        """Rows carry an instruction id; the trainer hands the policy each row's text (the suite's need)."""
        from crl.correction import row_instructions

        trainer = make_trainer(smoke_cache, tmp_path, batch_size=16)
        dataset = trainer.dataset
        assert dataset.instructions == [dataset.instruction] and not dataset.data[keys.INSTRUCTION_ID_KEY].any()
        dataset.instructions = [dataset.instruction, "stack the red cube on the green one"]
        ids = torch.arange(dataset.data.shape[0]) % 2
        dataset.data[keys.INSTRUCTION_ID_KEY] = ids
        trainer.prepare.instructions = dataset.instructions  # what the loop's row preparation reads the ids against
        seen, step_loss = [], trainer.step_losses[0]
        trainer.step_losses = [lambda batch: (seen.append(batch.clone()), step_loss(batch))[1]]
        for _ in range(3):
            assert torch.isfinite(torch.tensor(loss_of(trainer)))
        for batch in seen:
            texts = row_instructions(batch)
            assert texts == [dataset.instructions[i] for i in batch[keys.INSTRUCTION_ID_KEY].tolist()]
            assert len(set(texts)) == 2
        with pytest.raises(ValueError, match=r"instruction\(s\) \['push it'\] are not among the dataset's"):
            dataset.instruction_ids(["push it"])
        assert dataset.instruction_ids([dataset.instructions[1], dataset.instruction]).tolist() == [1, 0]

    def test_the_augmented_batch_is_what_the_loss_sees(self, smoke_cache, tmp_path):
        """``augment`` gets each row's text and its output is trained on: what recolouring relies on."""
        trainer = make_trainer(smoke_cache, tmp_path, batch_size=8)
        given, seen, step_loss = [], [], trainer.step_losses[0]

        def augment(batch, generator):
            given.append(list(batch.get_non_tensor(keys.INSTRUCTION_KEY)))
            batch.get((*keys.IMAGE_KEY, "base_camera")).zero_()
            batch.set_non_tensor(keys.INSTRUCTION_KEY, "push the cube away")
            return batch

        trainer.prepare.augment = augment
        trainer.step_losses = [lambda batch: (seen.append(batch.clone()), step_loss(batch))[1]]
        assert torch.isfinite(torch.tensor(loss_of(trainer)))
        assert given == [[trainer.dataset.instruction] * 8]
        assert seen[0].get_non_tensor(keys.INSTRUCTION_KEY) == "push the cube away"
        assert not seen[0].get((*keys.IMAGE_KEY, "base_camera")).any()  # zeros, shifted: still zeros

    def test_augment_runs_from_recolour_from(self, smoke_cache, tmp_path):
        """``curriculum.recolour_from``: the steps before it train on the rows as they are (a curriculum)."""
        trainer = make_trainer(smoke_cache, tmp_path, batch_size=8, recolour_from=2)
        calls = []
        trainer.prepare.augment = lambda batch, generator: (calls.append(trainer.step), batch)[1]
        for _ in range(4):
            loss_of(trainer)
        assert calls == [2, 3]
        with pytest.raises(ValueError, match=r"curriculum.recolour_from=10 must be in \[0, train.steps=10\)"):
            CurriculumConfig(recolour_from=10).check(10)

    def test_first_steps_share_ends_at_first_steps_until(self, smoke_cache, tmp_path):
        """``curriculum.first_steps_until``: the demos' first rows oversampled before it, every row equally likely from it."""
        trainer = make_trainer(smoke_cache, tmp_path, batch_size=64, first_steps_share=0.95, first_steps=1, first_steps_until=2)
        early = []
        for _ in range(4):
            trainer.run(until=trainer.step + 1)  # the curriculum is a callback of the loop
            early.append(float((trainer.sampler.sample()["step"] < 1).float().mean()))
        uniform = float((trainer.dataset.data["step"] < 1).float().mean())
        assert early[0] > 0.8 and max(early[2:]) < uniform + 0.2 < 0.8, (early, uniform)
        with pytest.raises(ValueError, match="curriculum.first_steps_until=5 ends an oversampling that curriculum.first_steps_share=0 never starts"):
            CurriculumConfig(first_steps_until=5)
        with pytest.raises(ValueError, match=r"curriculum.first_steps_until=10 must be a step in \(0, train.steps=10\)"):
            CurriculumConfig(first_steps_share=0.5, first_steps_until=10).check(10)

    def test_first_steps_share_until_the_words_are_used_then_first_steps_after(self, smoke_cache, tmp_path):
        """``first_steps_until=instruction``: the share holds until the logged instruction_effect reaches
        ``instruction_check_min``, then ``first_steps_after``; a resume past the switch draws with the second share."""
        texts = ["pick up the red cube", "pick up the blue cube"]

        def early_share(trainer, draws=16):
            return sum(float((trainer.sampler.sample()["step"] < 1).float().mean()) for _ in range(draws)) / draws

        common = dict(batch_size=16, first_steps=1, first_steps_share=0.95, first_steps_until="instruction", first_steps_after=0.5,
                      steps=4, log_every=2)
        never = make_trainer(smoke_cache, tmp_path / "never", instructions=texts, instruction_check_min=1e9, **common)
        never.run()
        assert early_share(never) > 0.85  # the words never count as used: the first share throughout
        assert all("first_steps_share" not in row for row in never.history)
        # any measured effect counts as use: the share ends at the first log row (step 2)
        used = make_trainer(smoke_cache, tmp_path / "used", instructions=texts, instruction_check_min=1e-12, **common)
        used.run()
        assert [(row["step"], row["first_steps_share"]) for row in used.history if "first_steps_share" in row] == [(2, 0.5)]
        assert 0.3 < early_share(used) < 0.7
        used.save_checkpoint()
        resumed = make_trainer(smoke_cache, tmp_path / "used", instructions=texts, instruction_check_min=1e9, **{**common, "steps": 6})
        assert early_share(resumed) > 0.85  # built with the first share
        assert resumed.maybe_resume()  # the switch is in the history it restored, whatever the check would say now
        assert 0.3 < early_share(resumed) < 0.7
        loss_of(resumed)
        assert 0.3 < early_share(resumed) < 0.7
        with pytest.raises(ValueError, match="first_steps_until='instruction' ends the first-steps share once the policy uses the words"):
            make_trainer(smoke_cache, tmp_path / "one", **common)  # rows of one instruction
        with pytest.raises(ValueError, match="first_steps_until='words' must be a step in"):
            CurriculumConfig(first_steps_share=0.5, first_steps_until="words").check(10)
        with pytest.raises(ValueError, match="first_steps_after=0.5 is the share from curriculum.first_steps_until on, which is null"):
            CurriculumConfig(first_steps_share=0.9, first_steps_after=0.5)
        with pytest.raises(ValueError, match=r"first_steps_after=1.0 must be in \[0, 1\)"):
            CurriculumConfig(first_steps_share=0.9, first_steps_until=5, first_steps_after=1.0)

    def test_resume_continues_at_the_saved_step(self, smoke_cache, tmp_path):
        first = make_trainer(smoke_cache, tmp_path)
        for _ in range(6):
            loss_of(first)
        first.save_checkpoint()
        continued = [loss_of(first) for _ in range(3)]

        second = make_trainer(smoke_cache, tmp_path)  # fresh weights, then the checkpoint
        assert second.maybe_resume() and second.step == 6
        a, b = first.optimizer.state_dict(), second.optimizer.state_dict()
        assert a["param_groups"][0]["lr"] == b["param_groups"][0]["lr"] != 0
        resumed = [loss_of(second) for _ in range(3)]
        assert resumed == pytest.approx(continued, rel=1e-5)  # same data order, weights and optimizer moments
        assert second.updater.scheduler.last_epoch == first.updater.scheduler.last_epoch

    def test_resume_refuses_another_policy_or_task(self, smoke_cache, tmp_path):
        first = make_trainer(smoke_cache, tmp_path)
        loss_of(first)
        first.save_checkpoint()
        with pytest.raises(ValueError, match=r"holds a different policy than this run builds \(compressor.k: 8 != 16\)"):
            make_trainer(smoke_cache, tmp_path, compressor={"k": 8}).maybe_resume()
        with pytest.raises(ValueError, match="is a checkpoint of task PickCube, not StackCube"):
            make_trainer(smoke_cache, tmp_path, task="StackCube").maybe_resume()
        suite = tmp_path / "suite"  # a suite's run resumed with other tasks of it (env.tasks)
        make_trainer(smoke_cache, suite, task="ColorSuite", tasks=["PickRedCube", "PickBlueCube"]).save_checkpoint()
        with pytest.raises(ValueError, match=r"was trained on ColorSuite's tasks \['PickRedCube', 'PickBlueCube'\], not \['PickRedCube'\]"):
            make_trainer(smoke_cache, suite, task="ColorSuite", tasks=["PickRedCube"]).maybe_resume()

    def test_resume_uses_the_checkpoints_tokenizer(self, smoke_cache, tmp_path):
        """The vocabulary the weights were trained with comes back with them, whatever the default is today."""
        from crl.modules.language import InstructionTokenizer, build_byte_tokenizer

        first = make_trainer(smoke_cache, tmp_path)
        first.save_checkpoint()
        instruction = first.dataset.instruction
        second = make_trainer(smoke_cache, tmp_path)
        second.policy.model.tokenizer = build_byte_tokenizer(["zebra crossing"] * 4)  # as if the default had changed
        second.policy.model.instructions = InstructionTokenizer(second.policy.model.tokenizer)
        assert second.maybe_resume()
        assert torch.equal(second.policy.model.instructions([instruction])[0], first.policy.model.instructions([instruction])[0])

    def test_trainer_state_loads_without_unpickling_code(self, smoke_cache, tmp_path):
        trainer = make_trainer(smoke_cache, tmp_path)
        trainer.save_checkpoint()
        state_file = trainer.last_checkpoint / "trainer.pt"
        state = torch.load(state_file, weights_only=True)  # what the trainer writes loads the safe way
        state["hook"] = TrainConfig()  # an arbitrary object: unpickling one can run code
        torch.save(state, state_file)
        with pytest.raises(ValueError, match=r"trainer.pt holds objects other than tensors and plain containers; refused"):
            make_trainer(smoke_cache, tmp_path).maybe_resume()
        state_file.write_bytes(state_file.read_bytes()[:100])
        with pytest.raises(ValueError, match="trainer.pt is not a readable trainer state"):
            make_trainer(smoke_cache, tmp_path).maybe_resume()

    def test_a_save_cut_off_between_its_renames_resumes_from_the_old_copy(self, smoke_cache, tmp_path, monkeypatch):
        import os

        first = make_trainer(smoke_cache, tmp_path)
        for _ in range(2):
            loss_of(first)
        first.save_checkpoint()  # step 2, complete
        loss_of(first)
        real, calls = os.replace, []

        def crash_before_the_new_one_lands(src, dst):
            calls.append(dst)
            if Path(dst) == tmp_path / "last" and ".ckpt-" in str(src):  # the old one moved away, the new not yet in place
                raise KeyboardInterrupt
            return real(src, dst)

        monkeypatch.setattr(os, "replace", crash_before_the_new_one_lands)
        with pytest.raises(KeyboardInterrupt):
            first.save_checkpoint()
        monkeypatch.undo()
        assert not (tmp_path / "last").exists() and list(tmp_path.glob(".last.old-*")) and list(tmp_path.glob(".ckpt-*"))

        second = make_trainer(smoke_cache, tmp_path)
        assert second.maybe_resume() and second.step == 2  # the newest complete checkpoint
        assert sorted(p.name for p in tmp_path.iterdir()) == ["last"]  # leftovers cleaned up

    def test_checkpoint_is_a_loadable_policy(self, smoke_cache, tmp_path):
        trainer = make_trainer(smoke_cache, tmp_path)
        loss_of(trainer)
        path = trainer.save_checkpoint()
        trainer.save_checkpoint()  # replacing it leaves one complete checkpoint
        assert sorted(p.name for p in tmp_path.iterdir()) == ["last"]
        loaded = CompressorVLAPolicy.from_pretrained(path / "policy")
        torch.testing.assert_close(loaded.model.action_std, trainer.policy.model.action_std)  # stats travel along


class TestLoop:
    """What any phase relies on: losses summed and logged by name, the collection step's cadence, and a
    resume that restores the tensors themselves."""

    def test_every_loss_entry_is_summed_and_logged_under_its_own_name(self, smoke_cache, tmp_path):
        from tensordict import TensorDict
        from torchrl.objectives import LossModule

        class ChunkMagnitude(LossModule):  # a second objective a phase could add: the predicted chunk's size
            def __init__(self, policy):
                super().__init__()
                self.policy = policy

            def forward(self, batch):
                chunk = self.policy(batch.select(*self.policy.in_keys).copy()).get(keys.ACTION_CHUNK_NORMALIZED_KEY)
                return TensorDict({"loss_magnitude": 0.1 * chunk.abs().mean(), "magnitude": chunk.abs().mean().detach()})

        trainer = make_trainer(smoke_cache, tmp_path, steps=2, log_every=2)
        trainer.losses.append(ChunkMagnitude(trainer.policy))
        trainer.step_losses = trainer.losses
        entries = trainer.train_step()
        assert set(entries) == {"loss_bc", "loss_magnitude"}  # the detached diagnostic is not a loss
        assert entries["loss_magnitude"] > 0
        trainer.run()
        row = next(r for r in trainer.history if "loss_bc" in r)
        assert row["step"] == 2 and row["loss_magnitude"] > 0

    def test_a_collection_step_runs_before_every_nth_update(self, smoke_cache, tmp_path):
        class Count(Collection):
            every = 3

            def __init__(self):
                self.at = []

            def __call__(self, trainer):
                self.at.append(trainer.step)
                trainer.policy.eval()  # the loop puts the policy back in training mode

        class Modes(Callback):
            def __init__(self):
                self.training = []

            def after_update(self, trainer):
                self.training.append(trainer.policy.training)

        trainer = make_trainer(smoke_cache, tmp_path, steps=7)
        trainer.collect, modes = Count(), Modes()
        trainer.callbacks.append(modes)
        trainer.run()
        assert trainer.collect.at == [0, 3, 6] and all(modes.training) and len(modes.training) == 7

    def test_resume_restores_the_weights_and_the_optimizer_moments(self, smoke_cache, tmp_path):
        first = make_trainer(smoke_cache, tmp_path)
        for _ in range(3):
            loss_of(first)
        first.save_checkpoint()
        second = make_trainer(smoke_cache, tmp_path)
        assert second.maybe_resume()
        for (name, a), b in zip(first.policy.model.state_dict().items(), second.policy.model.state_dict().values()):
            assert torch.equal(a, b), name
        moments_a, moments_b = first.optimizer.state_dict()["state"], second.optimizer.state_dict()["state"]
        assert moments_a.keys() == moments_b.keys() and moments_a
        for index in moments_a:
            for key in ("exp_avg", "exp_avg_sq", "step"):
                assert torch.equal(moments_a[index][key], moments_b[index][key]), (index, key)

    def test_a_resume_prints_the_sums_of_what_it_loaded_which_are_the_checkpoints(self, smoke_cache, tmp_path, capsys):
        from crl.training.loop import checkpoint_fingerprint, resume_fingerprint

        first = make_trainer(smoke_cache, tmp_path)
        for _ in range(2):
            loss_of(first)
        first.save_checkpoint()
        expected = checkpoint_fingerprint(tmp_path / "last")
        assert expected == resume_fingerprint(first.policy.model, first.optimizer)
        assert make_trainer(smoke_cache, tmp_path).maybe_resume()
        assert f"at step 2 ({expected})" in capsys.readouterr().out
        loss_of(first)  # another step changes both sums
        assert resume_fingerprint(first.policy.model, first.optimizer) != expected

    def test_a_last_checkpoint_without_its_trainer_state_is_refused(self, smoke_cache, tmp_path):
        trainer = make_trainer(smoke_cache, tmp_path)
        trainer.save_checkpoint()
        (trainer.last_checkpoint / TRAINER_STATE).unlink()  # e.g. a policy copied in by hand
        with pytest.raises(FileNotFoundError, match=r"last holds no trainer.pt: it is not a checkpoint this run can resume"):
            make_trainer(smoke_cache, tmp_path).maybe_resume()
        assert (trainer.last_checkpoint / "policy").is_dir()  # nothing was overwritten


class TestKeptSteps:
    def test_every_nth_step_keeps_the_policy_it_had_then(self, smoke_cache, tmp_path):
        """``keep_every``: ``steps/step-<N>/`` holds the policy of step N (the run's ``last/`` moves on)."""
        trainer = make_trainer(smoke_cache, tmp_path, steps=4, keep_every=2, checkpoint_every=4)
        name = next(n for n, p in trainer.policy.model.named_parameters() if n.startswith("action_head") and p.ndim == 2)
        at = {}
        for step in (1, 2, 3, 4):
            trainer.run(until=step)
            at[step] = dict(trainer.policy.model.named_parameters())[name].detach().clone()
        assert sorted(p.name for p in (tmp_path / "steps").iterdir()) == ["step-2", "step-4"]
        for step in (2, 4):
            kept = CompressorVLAPolicy.from_pretrained(KeepPolicy.directory(trainer.run_dir, step)).model
            torch.testing.assert_close(dict(kept.named_parameters())[name], at[step])
        assert not torch.allclose(at[2], at[4])
        with pytest.raises(ValueError, match=r"train.keep_every=0 must be positive"):
            TrainConfig(keep_every=0)


class TestMovingAverage:
    def test_the_average_is_evaluated_published_and_resumed(self, smoke_cache, tmp_path):
        """``ema_decay``: e_1 = w_1, e_t = d e_(t-1) + (1 - d) w_t; the checkpoint's policy is the average,
        ``trainer.pt`` the iterate, and a resumed run continues both exactly."""
        first = make_trainer(smoke_cache, tmp_path, ema_decay=0.5)
        name = next(n for n, p in first.policy.model.named_parameters() if n.startswith("action_head") and p.ndim == 2)
        iterates = []
        for _ in range(3):
            loss_of(first)
            iterates.append(dict(first.policy.model.named_parameters())[name].detach().clone())
        expected = iterates[0]
        for w in iterates[1:]:
            expected = 0.5 * expected + 0.5 * w
        averaged = dict(first.evaluation_policy().model.named_parameters())[name]
        torch.testing.assert_close(averaged, expected)
        assert not torch.allclose(averaged, iterates[-1])  # not the iterate

        path = first.save_checkpoint()
        continued = [loss_of(first) for _ in range(2)]
        # (loaded after continuing: building a policy draws from the global RNG that training also draws from)
        published = dict(CompressorVLAPolicy.from_pretrained(path / "policy").model.named_parameters())[name]
        torch.testing.assert_close(published, expected)

        second = make_trainer(smoke_cache, tmp_path, ema_decay=0.5)
        assert second.maybe_resume() and second.step == 3
        assert [loss_of(second) for _ in range(2)] == pytest.approx(continued, rel=1e-5)  # from the iterate
        torch.testing.assert_close(dict(second.evaluation_policy().model.named_parameters())[name],
                                   dict(first.evaluation_policy().model.named_parameters())[name])

        with pytest.raises(ValueError, match=r"was trained with a moving average of its weights and this run has train.ema_decay=0.0"):
            make_trainer(smoke_cache, tmp_path).maybe_resume()
        plain = tmp_path / "plain"
        make_trainer(smoke_cache, plain).save_checkpoint()
        with pytest.raises(ValueError, match=r"was trained without a moving average of its weights and this run has train.ema_decay=0.5"):
            make_trainer(smoke_cache, plain, ema_decay=0.5).maybe_resume()
        with pytest.raises(ValueError, match=r"train.ema_decay=1.0 must be in \[0, 1\)"):
            TrainConfig(ema_decay=1.0)


class TestSchedule:
    def test_paper_shape(self):
        cfg = TrainConfig(steps=300, warmup_steps=10, decay_at=2 / 3, decay_factor=0.1, lr=5e-4)
        opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=cfg.lr)
        sched = paper_schedule(opt, cfg)
        lrs = []
        for _ in range(300):
            lrs.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        assert lrs[0] == pytest.approx(5e-5) and lrs[10] == pytest.approx(5e-4) and lrs[199] == pytest.approx(5e-4)
        assert lrs[200] == pytest.approx(5e-5)

    def test_bad_values(self):
        with pytest.raises(ValueError, match="steps=-1 must be positive"):
            TrainConfig(steps=-1)
        with pytest.raises(ValueError, match="optim.lr=0"):
            TrainConfig(lr=0)


class TestRandomShift:
    def test_shifts_within_pad(self):
        images = torch.randint(0, 256, (16, 3, 32, 32), dtype=torch.uint8)
        out = random_shift(images, 4, torch.Generator().manual_seed(0))
        assert out.shape == images.shape and out.dtype == torch.uint8
        assert not torch.equal(out, images)
        assert torch.equal(random_shift(images, 0), images)
        # the centre of a shifted image is a translated copy of the original
        centre = out[:, :, 8:24, 8:24]
        found = [any(torch.equal(centre[i], images[i, :, 8 + dy : 24 + dy, 8 + dx : 24 + dx]) for dy in range(-4, 5) for dx in range(-4, 5)) for i in range(16)]
        assert all(found)
