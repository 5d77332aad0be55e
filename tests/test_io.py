"""crl.io: results file names keep their dots; atomic writes leave no temporary file."""

from pathlib import Path

from crl.io import with_extension, write_text_atomic


def test_a_results_stem_keeps_its_dots():
    assert with_extension(Path("out/correction-PickCube-share0.1"), ".json") == Path("out/correction-PickCube-share0.1.json")
    assert with_extension("out/ablation", ".md") == Path("out/ablation.md")


def test_a_stem_given_with_its_extension_is_not_doubled():
    assert with_extension("out/x.json", ".md") == Path("out/x.md")
    assert with_extension("out/x.md", ".json") == Path("out/x.json")


def test_an_atomic_write_leaves_only_the_file(tmp_path):
    path = write_text_atomic(tmp_path / "a" / "r.json", "{}")
    assert path.read_text() == "{}" and [p.name for p in path.parent.iterdir()] == ["r.json"]
