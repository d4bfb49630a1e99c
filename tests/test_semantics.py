import os

import pytest

from acapkit.errors import InputError
from acapkit.parts.semantics import CATEGORIES, guess_category, load_semantics, parse_semantics, read_semantics

REFERENCE = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "reference", "part_semantics")


@pytest.mark.parametrize(
    "category, count, root",
    [
        ("Chair", 55, "chair"),
        ("Table", 49, "table"),
        ("StorageFurniture", 36, "storage_furniture"),
        ("Lamp", 27, "lamp"),
        ("SynChair", 16, "chair"),
    ],
)
def test_shipped_semantics_load(category, count, root):
    sem = load_semantics(category)
    assert sem.category == category
    assert len(sem) == count
    assert sem.root == root
    assert sem.semantic_id(root) == 1
    assert sorted(sem.ids.values()) == list(range(1, count + 1))


@pytest.mark.skipif(not os.path.isdir(REFERENCE), reason="reference data not available")
@pytest.mark.parametrize("category", CATEGORIES)
def test_shipped_files_equal_the_reference(category):
    from importlib import resources

    shipped = (resources.files("acapkit") / "data" / "part_semantics" / f"{category}.txt").read_text()
    with open(os.path.join(REFERENCE, f"{category}.txt")) as fh:
        assert shipped == fh.read()


def test_lookups():
    sem = load_semantics("Chair")
    assert sem.semantic_id("chair/chair_base/regular_leg_base/leg") == 29
    assert sem.semantic_id("chair/chair_base/star_leg_base/star_leg_set/leg") == 40
    assert sem.semantic_id("chair/leg") is None
    assert "chair/chair_back" in sem and "chair_back" not in sem
    assert sem.is_leaf("chair/chair_back/back_support")
    assert not sem.is_leaf("chair/chair_back")


def test_guess_category_prefers_partnet_chair_over_synchair():
    assert guess_category("chair") == "Chair"
    assert guess_category("storage_furniture") == "StorageFurniture"
    assert guess_category("lamp") == "Lamp"
    with pytest.raises(InputError, match="no known category has root label 'sofa'"):
        guess_category("sofa")


def test_unknown_category_lists_the_known_ones():
    with pytest.raises(InputError, match="unknown category 'Sofa' \\(known: Chair, Table"):
        load_semantics("Sofa")


@pytest.mark.parametrize(
    "text, message",
    [
        ("1 chair subcomponents\n2 chair/back\n", "expected '<id> <full/path>"),
        ("1 chair subcomponents\n2 chair/back sometimes\n", "expected '<id> <full/path>"),
        ("1 chair subcomponents\nx chair/back leaf\n", "expected '<id> <full/path>"),
        ("1 chair subcomponents\n2 chair/back leaf\n3 chair/back leaf\n", "label 'chair/back' appears twice"),
        ("1 chair subcomponents\n1 chair/back leaf\n", "id 1 appears twice"),
        ("1 chair subcomponents\n2 chair/back/slat leaf\n", "has no parent 'chair/back'"),
        ("\n\n", "no labels"),
    ],
)
def test_parse_errors_name_the_line(text, message):
    with pytest.raises(InputError, match=message):
        parse_semantics(text, "Test", source="test.txt")


def test_parse_error_names_file_and_line():
    with pytest.raises(InputError) as info:
        parse_semantics("1 chair subcomponents\n2 chair/back maybe\n", "Test", source="test.txt")
    assert info.value.source == "test.txt:2"


def test_read_semantics_from_a_file(tmp_path):
    path = tmp_path / "Bench.txt"
    path.write_text("1 bench subcomponents\n2 bench/seat leaf\n3 bench/leg leaf\n")
    sem = read_semantics(path)
    assert sem.category == "Bench"
    assert sem.root == "bench"
    assert sem.semantic_id("bench/leg") == 3
    with pytest.raises(InputError, match="cannot read semantics"):
        read_semantics(tmp_path / "missing.txt")
