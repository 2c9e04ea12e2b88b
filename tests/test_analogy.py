"""The analogy parse: forms, word edits, and the nearest stored reading with the symbols swapped."""

from collections import Counter

import pytest

from cerlla.domain.expression import parse
from cerlla.parser.analogy import WEIGHT_FLOOR, Analogies, form, over_slots, word_edits
from cerlla.wvf.checkpoint import load_wvf

TIES = {"red": "Symbol_7", "blue": "Symbol_2", "green": "Symbol_8", "key": "Symbol_3", "ball": "Symbol_6",
        "box": "Symbol_5"}
"""Words and the shipped WVFs' symbols they name (as a learning run's store ties them)."""


@pytest.fixture(scope="module")
def signature():
    return load_wvf("cerlla/data/wvf").goal_signature


def test_a_form_numbers_slots_by_the_first_word_of_each_symbol():
    words, slots = form("fetch a red ball or a red box", TIES)
    assert words == ("fetch", "a", "slot_0", "slot_1", "or", "a", "slot_0", "slot_2")
    assert slots == {"Symbol_7": "slot_0", "Symbol_6": "slot_1", "Symbol_5": "slot_2"}
    assert form("grab it please", TIES) == (("grab", "it", "please"), {})


def test_word_edits_count_insertions_deletions_and_substitutions():
    assert word_edits("a b c".split(), "a b c".split()) == 0
    assert word_edits("lift a x".split(), "pick up a x".split()) == 2        # a substitution and an insertion
    assert word_edits([], "a b".split()) == 2
    assert word_edits("a x or b".split(), "a x and b".split()) == 1
    cost = {"or": 1.0, "please": 0.1}.get
    assert word_edits("a or b".split(), "a b please".split(), lambda w: cost(w, 0.5)) == pytest.approx(1.1)


def test_the_nearest_form_carries_its_reading_to_a_sentence_with_a_new_verb_and_noun(signature):
    analogies = Analogies([("pick up a red ball or a blue key", "Symbol_7 & Symbol_6 | Symbol_2 & Symbol_3"),
                           ("pick up a red ball", "Symbol_7 & Symbol_6"),
                           ("pick up a box that is not blue", "Symbol_5 & ~Symbol_2")], TIES, signature)
    assert analogies.weight["or"] == analogies.weight["not"] == 1.0          # each tells the readings apart
    assert analogies.weight["pick"] == analogies.weight["a"] == WEIGHT_FLOOR  # in every stored sentence: nothing
    expression, edits = analogies.nearest("lift a green box or a red ball")
    assert edits == pytest.approx(2 * WEIGHT_FLOOR)                 # "lift" (never stored) for "pick", "up" deleted
    assert parse(expression) == parse("Symbol_8 & Symbol_5 | Symbol_7 & Symbol_6")
    assert analogies.nearest("grab a key that is not green") == ("Symbol_3 & ~Symbol_8", pytest.approx(0.1))
    assert analogies.nearest("grab a key or a ball")[1] >= 1.0      # an "or" no stored two-slot form has


def test_a_reading_over_other_symbols_is_written_over_its_sentences_own_or_left_out(signature):
    assert over_slots(parse("Symbol_7 & ~Symbol_3"), ["Symbol_7", "Symbol_6", "Symbol_5"], signature) == \
        parse("Symbol_7 & (Symbol_6 | Symbol_5)")                 # the room's complement of keys: balls and boxes
    assert over_slots(parse("Symbol_7 & Symbol_3"), ["Symbol_7", "Symbol_3"], signature) == parse("Symbol_7 & Symbol_3")
    assert over_slots(parse("Symbol_7 & Symbol_3"), ["Symbol_2"], signature) is None
    analogies = Analogies([("a red ball or a red box", "Symbol_7 & ~Symbol_3"),
                           ("a ball or a key", "Symbol_7")], TIES, signature)              # no reading over ball, key
    assert analogies.readings == {3: {form("a red ball or a red box", TIES)[0]:
                                      Counter([parse("slot_0 & (slot_1 | slot_2)", ["slot_0", "slot_1", "slot_2"])])}}
    assert parse(analogies.nearest("a blue key or a blue ball")[0]) == parse("Symbol_2 & (Symbol_3 | Symbol_6)")
    assert analogies.nearest("a green box") is None             # two slots: no stored form has them


def test_the_reading_most_of_the_nearest_forms_share_wins(signature):
    analogies = Analogies([("get a red or blue key", "(Symbol_7 | Symbol_2) & Symbol_3"),
                           ("get a green or red ball", "(Symbol_8 | Symbol_7) & Symbol_6"),
                           ("get a blue or red box", "Symbol_2 | Symbol_7 | Symbol_5")], TIES, signature)   # a stray reading
    assert analogies.nearest("get a red or green box") == ("(Symbol_7 | Symbol_8) & Symbol_5", 0)
