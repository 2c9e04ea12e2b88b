"""The analogy parse: forms, word edits, the nearest stored reading with the symbols swapped, and
readings through constituents for Boolean forms no stored sentence has."""

from collections import Counter

import pytest

from cerlla.domain.expression import parse
from cerlla.parser.analogy import COLLAPSE_COST, KIND_PENALTY, Analogies, form, kinds_of, over_slots, word_edits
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
    assert "pick" not in analogies.weight and analogies.cost("a") == 0       # in every stored sentence: not read
    expression, edits = analogies.nearest("lift a green box or a red ball")
    assert edits == 0                                               # "lift" (never stored), "pick up": not read
    assert parse(expression) == parse("Symbol_8 & Symbol_5 | Symbol_7 & Symbol_6")
    assert analogies.nearest("grab a key that is not green") == ("Symbol_3 & ~Symbol_8", 0)
    assert analogies.nearest("grab a key or a ball")[1] >= 1.0      # an "or" no stored two-slot form has


def test_a_reading_over_other_symbols_is_written_over_its_sentences_own_or_left_out(signature):
    assert over_slots(parse("Symbol_7 & ~Symbol_3"), ["Symbol_7", "Symbol_6", "Symbol_5"], signature) == \
        parse("Symbol_7 & (Symbol_6 | Symbol_5)")                 # the room's complement of keys: balls and boxes
    assert over_slots(parse("Symbol_7 & Symbol_3"), ["Symbol_7", "Symbol_3"], signature) == parse("Symbol_7 & Symbol_3")
    assert over_slots(parse("Symbol_7 & Symbol_3"), ["Symbol_2"], signature) is None
    analogies = Analogies([("a red ball or a red box", "Symbol_7 & ~Symbol_3"),
                           ("a ball or a key", "Symbol_7")], TIES, signature)              # no reading over ball, key
    stored, _ = analogies.slotted(analogies.tokens("a red ball or a red box"), typed=True)  # one reading: no word tells
    assert stored == ("slot_0:kind_1", "slot_1:kind_0", "slot_0:kind_1", "slot_2:kind_0")
    assert analogies.readings == {3: {stored: Counter([parse("slot_0 & (slot_1 | slot_2)", ["slot_0", "slot_1", "slot_2"])])}}
    assert parse(analogies.nearest("a blue key or a blue ball")[0]) == parse("Symbol_2 & (Symbol_3 | Symbol_6)")
    assert analogies.nearest("a green box") is None             # two slots: no stored form has them


def test_the_reading_most_of_the_nearest_forms_share_wins(signature):
    analogies = Analogies([("get a red or blue key", "(Symbol_7 | Symbol_2) & Symbol_3"),
                           ("get a green or red ball", "(Symbol_8 | Symbol_7) & Symbol_6"),
                           ("get a blue or red box", "Symbol_2 | Symbol_7 | Symbol_5")], TIES, signature)   # a stray reading
    assert analogies.nearest("get a red or green box") == ("(Symbol_7 | Symbol_8) & Symbol_5", 0)


PAIRS = [("get a red key", "Symbol_7 & Symbol_3"), ("get a blue ball", "Symbol_2 & Symbol_6"),
         ("get a key", "Symbol_3"), ("get a ball", "Symbol_6"), ("get anything but a key", "~Symbol_3"),
         ("get a red or blue thing", "Symbol_7 | Symbol_2"), ("get a green thing", "Symbol_8"),
         ("get a key or a box", "Symbol_3 | Symbol_5"), ("get a red thing or a ball", "Symbol_7 | Symbol_6"),
         ("get a blue key or a red thing", "Symbol_2 & Symbol_3 | Symbol_7"),
         ("get a red ball or a green box", "Symbol_7 & Symbol_6 | Symbol_8 & Symbol_5")]
"""A store with no sentence of the forms "anything but a <colour> <type>", "a <colour> or
<colour> <type>" or "a <type> or a <colour> <type>"."""


def test_kinds_are_the_symbols_whose_goal_sets_are_pairwise_disjoint(signature):
    kinds = kinds_of({symbol: signature(parse(symbol)) for symbol in TIES.values()})
    colours, types = {kinds[TIES[w]] for w in ("red", "blue", "green")}, {kinds[TIES[w]] for w in ("key", "ball", "box")}
    assert len(colours) == len(types) == 1 and colours != types


def test_unseen_boolean_forms_are_read_through_constituents_the_store_shows(signature):
    analogies = Analogies(PAIRS, TIES, signature)
    patterns = {" ".join(p).replace(":", " ") for p in analogies.constituents}
    colour, type_ = analogies.kind["Symbol_7"], analogies.kind["Symbol_3"]
    assert f"slot_0 {colour} slot_1 {type_}" in patterns            # "red key": a type (and a colour) with red & key
    assert f"slot_0 {colour} or slot_1 {colour}" in patterns        # "red or blue": a colour
    for sentence, meaning in [("get anything but a green box", "~(Symbol_8 & Symbol_5)"),
                              ("get a red or green box", "(Symbol_7 | Symbol_8) & Symbol_5"),
                              ("get a ball or a green box", "Symbol_6 | Symbol_8 & Symbol_5"),
                              ("get a green box or a ball", "Symbol_8 & Symbol_5 | Symbol_6")]:
        expression, edits = analogies.nearest(sentence)
        assert signature(parse(expression)) == signature(parse(meaning)), sentence
        assert edits == pytest.approx(COLLAPSE_COST)               # one collapse, then a stored form word for word
    assert analogies.nearest("get a key or a red thing") == ("Symbol_3 | Symbol_7", pytest.approx(KIND_PENALTY))


def test_a_span_that_misreads_the_stored_pairs_is_no_constituent(signature):
    """ "key or a red" reads as a colour in "a key or a red thing" (``key | red``) and "box or a
    blue" in "a box or a blue thing", but the span collapsed misreads the stored "a blue key or a
    red thing" (as "a blue X thing": ``blue & (key | red)``, not ``blue & key | red``): it is not
    kept, and "a ball or a red box" keeps its reading."""
    pairs = PAIRS + [("get a key or a red thing", "Symbol_3 | Symbol_7"), ("get a box or a blue thing", "Symbol_5 | Symbol_2"),
                     ("get a red thing", "Symbol_7"), ("get a blue thing", "Symbol_2")]
    analogies = Analogies(pairs, TIES, signature)
    colour, type_ = analogies.kind["Symbol_7"], analogies.kind["Symbol_3"]
    span = (f"slot_0:{type_}", "or", f"slot_1:{colour}")
    assert analogies.constituents[(f"slot_0:{colour}", "or", f"slot_1:{colour}")]       # "red or blue" is kept
    assert span in {pattern for pattern, *_ in analogies.proposals()} and span not in analogies.constituents
    expression, _ = analogies.nearest("get a ball or a red box")
    assert signature(parse(expression)) == signature(parse("Symbol_6 | Symbol_7 & Symbol_5"))


def test_support_is_the_share_of_the_stored_evidence_behind_a_reading(signature):
    """``support``: the share of the nearest forms' sentences verified with the reading, times the
    precision of each constituent it is read through; None where there is no analogy parse."""
    agreeing = Analogies([("get a red or blue key", "(Symbol_7 | Symbol_2) & Symbol_3"),
                          ("get a green or red ball", "(Symbol_8 | Symbol_7) & Symbol_6")], TIES, signature)
    assert agreeing.support("fetch a red or green box") == 1.0
    stray = Analogies([("get a red or blue key", "(Symbol_7 | Symbol_2) & Symbol_3"),
                       ("get a green or red ball", "(Symbol_8 | Symbol_7) & Symbol_6"),
                       ("get a blue or red box", "Symbol_2 | Symbol_7 | Symbol_5")], TIES, signature)
    assert stray.support("get a red or green box") == pytest.approx(2 / 3)     # two of the form's three sentences
    assert stray.support("a green box") is None                                # no stored form of two slots
    analogies = Analogies(PAIRS + [("get anything but a ball", "Symbol_6"),        # a wrong reading in the store
                                   ("get anything but a box", "~Symbol_5")], TIES, signature)
    expression, edits = analogies.nearest("get anything but a green box")      # through "green box", a type
    assert signature(parse(expression)) == signature(parse("~(Symbol_8 & Symbol_5)")) and edits == COLLAPSE_COST
    precision = {c.reading: c.precision for c in analogies.constituents[(f"slot_0:{analogies.kind['Symbol_8']}",
                                                                          f"slot_1:{analogies.kind['Symbol_5']}")]}
    assert analogies.support("get anything but a green box") == pytest.approx(2 / 3 * max(precision.values()))


def test_a_build_that_shares_the_memo_of_an_earlier_one_reads_as_a_fresh_build(signature):
    """``Analogies(..., memo)``: the goal masks and slot rewritings an earlier build over fewer
    pairs worked out (and one whose words' ties differ) are reused, not changed: the grown store is
    read exactly as a build of its own reads it."""
    memo: dict = {}
    Analogies(PAIRS[:-3], TIES, signature, memo)
    Analogies(PAIRS, {word: symbol for word, symbol in TIES.items() if word != "box"}, signature, memo)
    shared, fresh = Analogies(PAIRS, TIES, signature, memo), Analogies(PAIRS, TIES, signature)
    assert memo["goals"] and memo["over_slots"]
    assert shared.stored == fresh.stored and shared.readings == fresh.readings and shared.weight == fresh.weight
    for sentence in ("get anything but a green box", "get a red or green box", "fetch a blue key please"):
        assert shared.nearest(sentence) == fresh.nearest(sentence)
