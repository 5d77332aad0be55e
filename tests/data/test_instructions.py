"""crl.data.instructions: training synonyms for a row's words, word dropout, and augmentations chained."""

import re

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from crl import keys
from crl.data.instructions import Chain, InstructionSynonyms, WordDropout, instruction_variants
from crl.data.recolour import CubeRecolour, rendered_chroma
from crl.envs.tasks import COLOR_RGBA, COLOR_SYNONYMS, COLOR_TRAIN_SYNONYMS, COLORS, color_tasks, get_task

TABLE = {"red": ("scarlet", "ruby"), "blue": ("navy",)}


def batch_of(texts: list[str]) -> TensorDict:
    batch = TensorDict({"action": torch.zeros(len(texts), 2)}, batch_size=[len(texts)])
    return batch.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(texts))


class TestInstructionSynonyms:
    def test_each_whole_word_is_replaced_by_one_of_its_own_synonyms(self):
        swap, generator = InstructionSynonyms(TABLE, share=1.0), torch.Generator().manual_seed(0)
        seen = set()
        for _ in range(40):
            out = swap.rewrite("stack the red cube on the blue cube", generator)
            top, base = re.fullmatch(r"stack the (\w+) cube on the (\w+) cube", out).groups()
            assert top in TABLE["red"] and base == "navy", out
            seen.add(top)
        assert seen == {"scarlet", "ruby"}  # every synonym drawn, each occurrence on its own
        assert swap.rewrite("the reddish bluebell", generator) == "the reddish bluebell"  # words, not parts of words

    def test_the_share_of_rows_rewritten_and_its_repeat_from_one_seed(self):
        swap, size = InstructionSynonyms(TABLE, share=0.25), 400
        first = swap(batch_of(["lift the red cube"] * size), torch.Generator().manual_seed(3)).get_non_tensor(keys.INSTRUCTION_KEY)
        assert 0.18 < sum(t != "lift the red cube" for t in first) / size < 0.32
        again = swap(batch_of(["lift the red cube"] * size), torch.Generator().manual_seed(3)).get_non_tensor(keys.INSTRUCTION_KEY)
        assert again == first
        one = TensorDict({}, batch_size=[3]).set_non_tensor(keys.INSTRUCTION_KEY, "lift the blue cube")  # one text for all rows
        assert InstructionSynonyms(TABLE, 1.0)(one).get_non_tensor(keys.INSTRUCTION_KEY) == ["lift the navy cube"] * 3

    def test_variants_are_every_combination_of_the_words(self):
        swap = InstructionSynonyms(TABLE, share=1.0)
        variants = swap.variants("put the red cube on the blue cube")
        assert variants[0] == "put the red cube on the blue cube" and len(variants) == len(set(variants)) == 3 * 2
        assert swap.variants("lift the green cube") == ["lift the green cube"]

    def test_bad_tables_and_shares_are_refused(self):
        with pytest.raises(ValueError, match=r"synonym share=0 must be in \(0, 1\]"):
            InstructionSynonyms(TABLE, share=0)
        with pytest.raises(ValueError, match="synonyms is empty"):
            InstructionSynonyms({}, share=1.0)
        with pytest.raises(ValueError, match=r"synonyms\['red'\]='scarlet' must be a non-empty list"):
            InstructionSynonyms({"red": "scarlet"}, share=1.0)
        with pytest.raises(ValueError, match=r"synonyms\['red'\] has \['blue'\], which the table rewrites too"):
            InstructionSynonyms({"red": ("blue",), "blue": ("navy",)}, share=1.0)


class TestTrainingSynonyms:
    def test_training_words_are_new_and_never_in_a_held_out_phrasing(self):
        words = {w for others in COLOR_TRAIN_SYNONYMS.values() for w in others}
        assert set(COLOR_TRAIN_SYNONYMS) == set(COLORS) and all(len(o) >= 2 for o in COLOR_TRAIN_SYNONYMS.values())
        assert not words & (set(COLORS) | set(COLOR_SYNONYMS.values()))
        for task in color_tasks():
            for text in get_task(task).heldout_instructions:
                assert not words & set(re.findall(r"\w+", text)), text

    def test_recolouring_then_synonyms_keeps_the_row_naming_the_recoloured_cube(self):
        """Chained: the recolouring rewrites "red" to the permuted colour, then that colour's synonym replaces it."""
        chain = Chain(CubeRecolour(COLOR_RGBA, share=1.0), InstructionSynonyms(COLOR_TRAIN_SYNONYMS, share=1.0))
        size = 64
        image = torch.zeros(size, 3, 4, 4, dtype=torch.uint8)
        image[:, :, 0, 0] = (rendered_chroma(COLOR_RGBA["red"]) * 200).round().to(torch.uint8)  # one red cube pixel, top left
        batch = TensorDict({"observation": {"image": {"base_camera": image}}}, batch_size=[size])
        batch.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(["lift the red cube"] * size))
        out = chain(batch, torch.Generator().manual_seed(0))
        recolour = chain.augments[0]
        for row, text in enumerate(out.get_non_tensor(keys.INSTRUCTION_KEY)):
            word = text.split()[2]
            named = next(c for c, others in COLOR_TRAIN_SYNONYMS.items() if word in others)
            assert recolour.label(out.get(("observation", "image", "base_camera"))[row : row + 1])[0, 0, 0] == COLORS.index(named)

    def test_the_standardisation_sees_every_phrasing_an_augment_writes(self):
        swap = InstructionSynonyms(TABLE, share=0.5)
        texts = ["lift the red cube", "lift the green cube", "lift the red cube"]
        assert instruction_variants(texts, None) == ["lift the red cube", "lift the green cube"]
        assert instruction_variants(texts, swap) == ["lift the red cube", "lift the scarlet cube", "lift the ruby cube",
                                                     "lift the green cube"]
        assert instruction_variants(texts, Chain(CubeRecolour(COLOR_RGBA, share=1.0), swap)) == instruction_variants(texts, swap)
        with pytest.raises(ValueError, match="Chain\\(\\) of no augmentations"):
            Chain()


class TestWordDropout:
    def test_the_kept_words_always_stay_and_the_others_go_at_the_rate_asked(self):
        dropout, generator = WordDropout(0.4, keep={"red"}), torch.Generator().manual_seed(0)
        text = "to the goal, carry the red box"
        kept_other = 0
        for _ in range(500):
            words = dropout.rewrite(text, generator).split()
            assert "red" in words and set(words) <= set(text.split())
            source = iter(text.split())
            assert all(w in source for w in words)  # a subsequence: order kept, nothing added
            kept_other += len(words) - 1
        assert kept_other / (500 * 6) == pytest.approx(0.6, abs=0.03)  # six droppable words, each kept 60%

    def test_a_row_never_loses_every_word_and_batches_are_rewritten_per_row(self):
        everything = WordDropout(1.0, keep=())
        assert everything.rewrite("lift the cube") == "lift the cube"
        batch = WordDropout(1.0, keep=set(COLORS))(batch_of(["lift the blue cube", "pick up the red cube"]))
        assert batch.get_non_tensor(keys.INSTRUCTION_KEY) == ["blue", "red"]
        for p in (0.0, 1.5):
            with pytest.raises(ValueError, match=rf"word dropout p={p} must be in \(0, 1\]"):
                WordDropout(p, keep=())
