"""experiments/instruction_embeddings.py, attention_named.py, grounding_probe.py, input_effects.py and
benchmarks/instruction_following.py: their measures on known inputs, and the cube positions they read off the
simulator."""

import pytest
import torch

from tests.conftest import load_benchmark, load_experiment


@pytest.fixture(scope="module")
def embeddings():
    return load_experiment("instruction_embeddings")


@pytest.fixture(scope="module")
def attention():
    return load_experiment("attention_named")


@pytest.fixture(scope="module")
def probe():
    return load_experiment("grounding_probe")


@pytest.fixture(scope="module")
def following():
    return load_benchmark("instruction_following")


class TestNearestTask:
    def test_vectors_at_their_own_task_score_one_and_swapped_ones_zero(self, embeddings):
        train = torch.eye(3).repeat_interleave(2, dim=0)  # two phrasings per task, task i along axis i
        tasks = [0, 0, 1, 1, 2, 2]
        held = torch.eye(3) + 0.1
        right = embeddings.score(train, tasks, held, [0, 1, 2])
        assert right["nearest_task_accuracy"] == 1.0 and right["margin"] > 0
        wrong = embeddings.score(train, tasks, held, [1, 2, 0])
        assert wrong["nearest_task_accuracy"] == 0.0 and wrong["margin"] < 0
        assert wrong["per_paraphrase_correct"] == [False, False, False]


class TestAttentionMass:
    def test_all_weight_on_one_patch_is_found_at_its_centre_only(self, attention):
        heat = torch.zeros(8, 8)
        heat[2, 5] = 1.0  # patch row 2, column 5 of 8-px patches: pixels 16-23 (rows), 40-47 (columns)
        assert attention.mass_near(heat, 64, (44.0, 20.0), radius=3.0) == pytest.approx(32 / 64)  # 6x6 pixels but the 4 corners
        assert attention.mass_near(heat, 64, (44.0, 20.0), radius=20.0) == pytest.approx(1.0)
        assert attention.mass_near(heat, 64, (10.0, 50.0), radius=4.0) == 0.0

    @pytest.mark.slow  # ~15 s: a colour scene in the real simulator
    def test_projected_cube_centres_show_the_cubes_colour(self, attention):
        from crl import keys
        from crl.envs import make_env
        from crl.envs.color_cubes import PALETTE

        env = make_env("PickRedCube", image_size=64)
        try:
            frame = env.reset(seed=1_000_001)[(*keys.IMAGE_KEY, "base_camera")]
            pixels = attention.cube_pixels(env, "base_camera")
        finally:
            env.close()
        assert sorted(pixels) == sorted(PALETTE)  # every cube of the v2 scenes
        for colour, (u, v) in pixels.items():
            rgb = frame[:, int(v), int(u)].float()
            assert rgb.argmax() == torch.tensor(PALETTE[colour][:3]).argmax(), (colour, rgb.tolist())


class TestTokenReliance:
    def test_a_group_identical_across_scenes_scores_zero_and_one_that_differs_does_not(self, attention):
        """Swapping in the next scene's tokens of one group changes the chunk only where that group's tokens differ."""
        from crl.modules.factory import load_config_group, policy_from_config

        torch.manual_seed(0)
        policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=4,
                                    proprio_dim=3).eval()
        groups = attention.token_groups(policy)
        k, total = policy.config.compressor.k, policy.model.tokens_per_image
        assert groups == {"stc": slice(0, k), "src": slice(k, total)}
        width = policy.model.action_queries.shape[-1]
        stc = torch.randn(1, k, width)  # the same STC tokens in both scenes, SRC's differ
        scenes = [{"red": (torch.cat([stc, torch.randn(1, total - k, width)], 1), torch.randn(1, 3), "pick up the red cube")}
                  for _ in range(2)]
        with torch.no_grad():
            reliance = attention.token_reliance(policy, scenes)
        assert reliance["stc"] == pytest.approx(0.0, abs=1e-6)
        assert reliance["src"] > 1e-3 and reliance["all"] > 1e-3, reliance


class TestInputEffects:
    def test_rows_of_the_step_range_with_the_state_columns(self, smoke_cache):
        """experiments/input_effects.py reads the demo rows of a step range, with each proprio entry's columns, and
        measures every entry on them; a range without two rows is refused naming it."""
        from crl import keys
        from crl.modules.factory import load_config_group, policy_from_config
        from crl.training import state_effects

        effects = load_experiment("input_effects")
        torch.manual_seed(0)
        policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=4,
                                    proprio_dim=20, proprio=["qpos", "is_grasped", "tcp_pose", "goal_pos"]).eval()
        batch, columns = effects.demo_rows(smoke_cache, policy, (8, 40), rows=6, demos=4)
        assert batch.shape[0] == 6 and bool(((batch["step"] >= 8) & (batch["step"] < 40)).all())
        assert batch.get(keys.STATE_KEY).shape[-1] == 20 and list(columns) == ["qpos", "is_grasped", "tcp_pose", "goal_pos"]
        with torch.no_grad():
            measured = state_effects(policy, batch, columns, rows=6)
        assert {"qpos", "tcp_pose", "goal_pos"} <= set(measured) and all(v > 0 for v in measured.values())
        with pytest.raises(ValueError, match="--steps 5000 6000: 0 rows of"):
            effects.demo_rows(smoke_cache, policy, (5000, 6000), rows=6, demos=4)


class TestPointing:
    def test_a_motion_towards_a_cube_names_that_cube_and_the_opposite_motion_does_not(self, following):
        tcp = torch.tensor([0.0, 0.0])
        cubes = {"red": torch.tensor([0.1, 0.0]), "blue": torch.tensor([0.0, 0.1]), "green": torch.tensor([-0.1, -0.05])}
        assert following.pointing(torch.tensor([0.02, 0.001]), tcp, cubes, "red") == (1.0, pytest.approx(1.0, abs=2e-3))
        top1, cosine = following.pointing(torch.tensor([-0.02, 0.0]), tcp, cubes, "red")
        assert top1 == 0.0 and cosine == pytest.approx(-1.0)
        assert following.pointing(torch.tensor([0.0, 0.03]), tcp + 0.01, cubes, "blue")[0] == 1.0  # directions from the TCP

    def test_summary_averages_rows_and_changes(self, following):
        out = following.summarise([(1.0, 0.5), (0.0, -0.1)], [0.2, 0.4])
        assert out == {"top1": 0.5, "cosine": pytest.approx(0.2), "change": pytest.approx(0.3), "pairs": 2}
        assert following.summarise([(1.0, 1.0)], [])["change"] is None

    def test_a_template_names_each_cube_by_its_word_or_its_held_out_synonym(self, following):
        phrases = following.template_phrases("grab the {synonym} block, not the {colour} one")
        assert phrases["PickRedCube"] == "grab the crimson block, not the red one"
        assert phrases["PickYellowCube"] == "grab the golden block, not the yellow one" and len(phrases) == 4
        with pytest.raises(ValueError, match="names no cube"):
            following.template_phrases("pick up the cube")
        with pytest.raises(ValueError, match="unknown field 'shape'"):
            following.template_phrases("pick up the {colour} {shape}")


class TestGroundingProbe:
    def test_keeps_the_first_steps_rows_only(self, probe):
        from tensordict import TensorDict

        from crl.data.dataset import DemoDataset

        data = TensorDict({"step": torch.tensor([0, 4, 8, 0, 4]), "episode": torch.tensor([0, 0, 0, 1, 1])}, batch_size=[5])
        dataset = DemoDataset(data=data, instruction="a", stats={}, seeds=[0, 1], instructions=["a", "b"])
        assert probe.first_rows(dataset, 1).data["episode"].tolist() == [0, 1]
        assert probe.first_rows(dataset, 5).data["step"].tolist() == [0, 4, 0, 4]
        assert probe.first_rows(dataset, 1).instructions == ["a", "b"]  # the rows' instruction ids stay valid
        with pytest.raises(ValueError, match="--first-steps=0 keeps no row"):
            probe.first_rows(dataset, 0)

    def test_the_other_instruction_is_another_pick_task_in_the_same_phrasing(self, probe):
        # the suite lists each task's phrasings together: red 0, 1; green 2, 3; blue 4, 5; yellow 6, 7
        assert [probe.other_task_phrasing(i, 8) for i in range(8)] == [2, 3, 4, 5, 6, 7, 0, 1]
        with pytest.raises(ValueError, match="7 instructions do not split evenly"):
            probe.other_task_phrasing(0, 7)


class TestColourReadout:
    def test_a_readout_carries_to_synonyms_placed_on_their_colour_and_not_to_misplaced_ones(self, embeddings, tmp_path):
        """A static embedding built so that each held-out synonym is its colour's vector and each training-only
        synonym the next colour's: the probe must score the first 100% and the second 0%."""
        import re

        from tokenizers import Tokenizer, models, pre_tokenizers

        from crl.envs.tasks import COLOR_SYNONYMS, COLOR_TRAIN_SYNONYMS, COLORS, get_task
        from crl.modules import PolicyConfig
        from crl.modules.text import save_static_embedding
        from crl.modules.vla import CompressorVLA

        names = [f"Pick{c.title()}Cube" for c in COLORS]
        texts = [p for n in names for p in (*get_task(n).phrasings("train"), *get_task(n).phrasings("heldout"))]
        words = sorted({w for t in texts for w in re.findall(r"\w+|[^\w\s]", t)}
                       | {w for ws in COLOR_TRAIN_SYNONYMS.values() for w in ws})
        vocab = {"<unk>": 0, **{w: i + 1 for i, w in enumerate(words)}}
        torch.manual_seed(0)
        table = 0.1 * torch.randn(len(vocab), 16)
        for k, colour in enumerate(COLORS):
            direction = torch.zeros(16)
            direction[k] = 3.0
            table[vocab[colour]] = table[vocab[COLOR_SYNONYMS[colour]]] = direction
            for w in COLOR_TRAIN_SYNONYMS[COLORS[(k + 1) % 4]]:
                table[vocab[w]] = direction  # a training-only synonym placed on the next colour
        backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
        backend.pre_tokenizer = pre_tokenizers.Whitespace()
        path = save_static_embedding(tmp_path / "table", table, backend.to_str())

        result = embeddings.readout_probe(CompressorVLA(PolicyConfig(text_encoder={"pretrained": str(path)})), names)
        accuracy = result["accuracy"]
        assert accuracy["held-out phrasing 1"] == accuracy["held-out phrasing 2"] == 1.0
        assert accuracy["held-out synonym in a training phrasing"] == 1.0
        assert accuracy["training-only synonym in a training phrasing"] == 0.0
        assert result["texts"]["held-out synonym in a training phrasing"][2] == "pick up the azure cube and move it to the goal"
