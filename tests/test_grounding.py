"""The grounded T=0 parse: symbols tied to absent words, left-out ones, repeats and empty goal
sets are caught from the store's ties and the WVF's values; the greedy parse stands otherwise."""

import pytest

from cerlla.domain.expression import parse
from cerlla.parser.grounding import disagreement, flaws, literals, named_symbols, repeats

TIES = {"red": "Symbol_7", "green": "Symbol_8", "key": "Symbol_3", "ball": "Symbol_6"}


def test_named_symbols_follow_the_words_order_once_each():
    assert named_symbols("a key or a red key", TIES) == ["Symbol_3", "Symbol_7"]
    assert named_symbols("grab an item", TIES) == []


def test_disagreement_counts_symbols_of_absent_words_and_left_out_ones():
    assert disagreement("grab a red item", parse("Symbol_7 & Symbol_3"), TIES) == 1      # "key" is absent
    assert disagreement("grab a red ball", parse("Symbol_6"), TIES) == 1                 # red left out
    assert disagreement("grab a red ball", parse("Symbol_7 & Symbol_6"), TIES) == 0
    assert disagreement("a key or a ball", parse("~Symbol_5"), TIES) == 2                # neither word's symbol
    assert disagreement("grab a red thing", parse("Symbol_7 & Symbol_1"), TIES) == 0     # Symbol_1: no word yet


def test_the_rooms_complement_is_no_disagreement():
    """'a red ball or a red box' as red & not key (the types that are not keys): the negated
    symbol of an absent word stands for the named symbols left out; not so where none is left out."""
    assert disagreement("a red ball or a red box", parse("Symbol_7 & ~Symbol_3"), TIES) == 0
    assert disagreement("a red ball or a red box", parse("Symbol_7 & Symbol_3"), TIES) == 2
    assert disagreement("anything but red or a ball", parse("~Symbol_7 & ~Symbol_6 & ~Symbol_3"), TIES) == 1


def test_repeats_count_leaves_beyond_one_per_symbol():
    assert repeats(parse("Symbol_7 & (Symbol_7 | Symbol_8)")) == 1
    assert repeats(parse("Symbol_7 & Symbol_3 | Symbol_7 & Symbol_6")) == 1
    assert repeats(parse("~(Symbol_7 & Symbol_3)")) == 0


def test_literals_carry_their_polarity_through_negations():
    assert literals(parse("~(Symbol_7 & ~Symbol_3) | Symbol_7")) == {("Symbol_7", False), ("Symbol_3", True),
                                                                       ("Symbol_7", True)}


def test_flaws_order_the_rules_words_first_then_repeats_kept_literals_and_word_order():
    sentence = "get a green key or a red ball"
    read = literals(parse("(Symbol_8 | Symbol_7) & Symbol_3"))                # the greedy parse left out ball
    ranked = sorted(["(Symbol_8 | Symbol_7) & Symbol_3", "(Symbol_8 | Symbol_7) & (Symbol_3 | Symbol_6)",
                     "Symbol_8 & Symbol_3 | Symbol_7 & Symbol_6", "Symbol_8 & Symbol_3 | Symbol_7 & Symbol_6 & Symbol_7",
                     "Symbol_8 & Symbol_3 | ~Symbol_7 & Symbol_6"], key=lambda text: flaws(sentence, text, parse(text), TIES, read))
    assert ranked == ["Symbol_8 & Symbol_3 | Symbol_7 & Symbol_6",             # in the words' order
                      "(Symbol_8 | Symbol_7) & (Symbol_3 | Symbol_6)",         # red before key: one pair out of order
                      "Symbol_8 & Symbol_3 | ~Symbol_7 & Symbol_6",            # keeps one literal fewer
                      "Symbol_8 & Symbol_3 | Symbol_7 & Symbol_6 & Symbol_7",  # a repeat
                      "(Symbol_8 | Symbol_7) & Symbol_3"]                      # ball left out


@pytest.fixture(scope="module")
def grounded():
    """A GroundedParser over the untouched local model and a store that ties red, green, key and
    ball to their symbols under the shipped WVFs."""
    from cerlla.parser.grounding import GroundedParser
    from cerlla.parser.llm import LocalModel
    from cerlla.parser.parsers import FinetunedParser
    from cerlla.parser.store import Example, ExampleStore
    from cerlla.wvf.checkpoint import load_wvf

    store = ExampleStore()
    for instruction, expression in [("pick up a red key", "Symbol_7 & Symbol_3"), ("pick up a green ball", "Symbol_8 & Symbol_6"),
                                    ("pick up a key", "Symbol_3"), ("pick up a ball", "Symbol_6"),
                                    ("pick up a red object", "Symbol_7"), ("pick up a green object", "Symbol_8"),
                                    ("pick up a box", "Symbol_5"), ("pick up a red key or a ball", "Symbol_7 & Symbol_3 | Symbol_6")]:
        store.add(Example(instruction, expression, 1.0, 0))
    parser = FinetunedParser(LocalModel(progress=lambda m: None), store)
    return GroundedParser(parser, load_wvf(None).goal_signature)


@pytest.mark.slow
def test_the_grounded_parse_drops_what_the_words_do_not_name(grounded):
    ties = grounded.store.word_symbols()
    assert {w: ties.get(w) for w in TIES} == TIES
    assert grounded.t0("grab a red item", "Symbol_7 & Symbol_3", ties) == "Symbol_7"       # not ~Symbol_7
    assert grounded.t0("grab anything but a red item", "~Symbol_7 | ~Symbol_3", ties) == "~Symbol_7"
    assert grounded.t0("grab a red ball", "Symbol_7 & Symbol_6", ties) == "Symbol_7 & Symbol_6"   # stands
    assert grounded.t0("grab a red thing", "Symbol_2", {}) == "Symbol_2"        # nothing tied: greedy stands


@pytest.mark.slow
def test_empty_goal_sets_and_repeats_are_repaired_keeping_the_greedy_literals(grounded):
    """An empty goal set (``red & ~red``) and a repeat (``red & (red | green)``) are replaced by the
    model's likeliest of the candidates over the words' symbols that have neither flaw and keep
    as many of the greedy parse's literals."""
    ties = grounded.store.word_symbols()
    alone = grounded.parser.likeliest("grab an object that is not red", ["Symbol_7", "~Symbol_7"])
    assert grounded.t0("grab an object that is not red", "Symbol_7 & ~Symbol_7", ties) == alone
    assert not grounded.signature(parse("Symbol_7 & Symbol_8"))               # no object is both red and green
    assert grounded.t0("grab a red or green thing", "Symbol_7 & (Symbol_7 | Symbol_8)", ties) == "Symbol_7 | Symbol_8"


@pytest.mark.slow
def test_greedy_of_the_grounded_parser_is_the_grounded_greedy_parse(grounded):
    instructions = ["pick up a red key", "grab a red item"]
    plain = grounded.parser.greedy(instructions)
    ties = grounded.store.word_symbols()
    assert grounded.greedy(instructions) == [grounded.t0(i, p, ties) for i, p in zip(instructions, plain)]


@pytest.mark.slow
def test_verified_goal_sets_and_parses_with_nothing_to_repair_stand(grounded):
    """The room's shorter equivalents read unlike their words: 'neither a key nor a ball' is a box.
    Such a parse stands when no candidate over the words' symbols keeps any of its literals, and
    any parse stands that rewards the goals of the instruction's verified example."""
    ties = grounded.store.word_symbols()
    assert grounded.t0("take a thing that is neither a key nor a ball", "Symbol_5", ties) == "Symbol_5"
    odd = "Symbol_6 | Symbol_7 & ~Symbol_6 & ~Symbol_5"                       # a red key or a ball, with a repeat
    assert grounded.t0("pick up a red key or a ball", odd, ties) == odd
    assert grounded.t0("fetch a red key or a ball", odd, ties) != odd   # not verified: repaired


@pytest.mark.slow
def test_a_repeat_that_is_only_a_way_of_writing_keeps_its_goals(grounded):
    """'a red or green key' as red & key | green & key: the repair keeps its goal set."""
    ties = grounded.store.word_symbols()
    assert grounded.t0("pick up a red or green key", "Symbol_7 & Symbol_3 | Symbol_8 & Symbol_3",
                             ties) == "Symbol_3 & (Symbol_7 | Symbol_8)"


@pytest.mark.slow
def test_cerlla_parse_with_a_beam_answers_the_grounded_parse(grounded):
    """`cerlla parse` draws the T=0 parse as its beam's first row: grounded there too."""
    from cerlla.parser.run import RunParser
    from cerlla.wvf.checkpoint import load_wvf

    instruction = "grab a red item"
    run_parser, wvf = RunParser(grounded, grounded.store), load_wvf(None)
    row = run_parser.parse([instruction], wvf, beam=4)[0]
    assert row["expression"] == grounded.greedy([instruction])[0]


@pytest.mark.slow
def test_a_sentences_confidence_is_the_same_alone_in_a_batch_and_every_time(grounded):
    """Each beam is drawn from the seed and its instruction alone: `cerlla parse` is reproducible,
    and leaves the caller's random state as it was."""
    import torch

    from cerlla.parser.run import RunParser
    from cerlla.wvf.checkpoint import load_wvf

    run_parser, wvf = RunParser(grounded, grounded.store), load_wvf(None)
    sentences = ["grab a green item", "fetch anything but a red key"]
    state = torch.random.get_rng_state()
    together = run_parser.parse(sentences, wvf, beam=4)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert run_parser.parse(sentences, wvf, beam=4) == together
    assert [run_parser.parse([s], wvf, beam=4)[0] for s in reversed(sentences)] == together[::-1]
    samples = [grounded.parser.samples(sentences[1], 6, 1.0) for _ in range(3)]   # unseeded draws do differ
    assert len({tuple(s) for s in samples}) > 1


@pytest.mark.slow
def test_the_analogy_parse_reads_a_new_sentence_as_its_nearest_stored_form_else_grounded(grounded):
    """With ``analogy``: a verified goal set stands; a sentence with a new verb reads as the stored
    sentence of its form ("pick up a red key or a ball"), whatever the greedy parse; a sentence
    with more slots than any stored form reads through a constituent ("green ball" a type, as "a
    green ball" and "a ball" show); one that no stored form nor constituent reads gets the
    grounded parse; the analogies follow the store.  ``cerlla parse`` reads a new sentence by
    analogy without the model, its confidence the store's support; a verified one by the model,
    its confidence the beam's agreement."""
    from cerlla.parser.grounding import GroundedParser
    from cerlla.parser.parsers import FinetunedParser
    from cerlla.parser.run import RunParser
    from cerlla.parser.store import Example, ExampleStore
    from cerlla.wvf.checkpoint import load_wvf

    store = ExampleStore()
    for example in grounded.store.examples.values():
        store.add(example)
    analogy = GroundedParser(FinetunedParser(grounded.parser.llm, store), grounded.signature, analogy=True)
    ties = store.word_symbols()
    assert analogy.t0("pick up a red key", "Symbol_7 & Symbol_3", ties) == "Symbol_7 & Symbol_3"
    assert analogy.t0("fetch a green key or a ball", "Symbol_2", ties) == "Symbol_8 & Symbol_3 | Symbol_6"
    assert analogy.t0("pick up a red key", "Symbol_2", ties) == "Symbol_7 & Symbol_3"      # its own reading
    four = "grab a red key or a green ball"
    assert grounded.signature(parse(analogy.t0(four, "Symbol_7", ties))) == \
        grounded.signature(parse("Symbol_7 & Symbol_3 | Symbol_8 & Symbol_6"))
    none = "grab whatever you like"                               # no word tied to a symbol: no stored form of 0 slots
    assert analogy.by_analogy(none) is None and analogy.t0(none, "Symbol_7", ties) == grounded.t0(none, "Symbol_7", ties)
    instructions = ["fetch a green key or a ball", "grab a red item"]
    plain = grounded.parser.greedy(instructions)
    assert analogy.greedy(instructions) == [analogy.t0(i, p, ties) for i, p in zip(instructions, plain)]
    known = "pick up a green key or a ball"                       # every word stored: the store's support
    assert analogy.analogy_read(known) == ("Symbol_8 & Symbol_3 | Symbol_6", 1.0) == \
        (analogy.by_analogy(known), analogy.analogies().support(known))
    assert analogy.analogy_read("fetch a green key or a ball") == ("Symbol_8 & Symbol_3 | Symbol_6", None)  # "fetch": new
    assert analogy.analogy_read("pick up a red key") is None      # a verified sentence: the model's parse first
    rows = RunParser(analogy, store).parse([known, "fetch a green key or a ball", "pick up a red key"],
                                           load_wvf(None), beam=3)
    assert [r["expression"] for r in rows[:2]] == ["Symbol_8 & Symbol_3 | Symbol_6"] * 2
    assert rows[0]["confidence"] == 1.0                           # read without the model
    assert all(0 <= r["confidence"] <= 1 for r in rows[1:]) and sorted(rows[2]["goals"]) == [["red", "key"]]
    built = analogy.analogies()
    assert analogy.analogies() is built
    store.add(Example("pick up a red key or a green ball", "Symbol_7 & Symbol_3 | Symbol_8 & Symbol_6", 1.0, 0))
    assert analogy.analogies() is not built
    assert analogy.t0("lift a green key or a red ball", "Symbol_7", ties) == "Symbol_8 & Symbol_3 | Symbol_7 & Symbol_6"


@pytest.mark.slow
def test_the_beams_agreement_is_weighed_by_how_near_the_sentence_is_to_the_stored_forms(grounded):
    """A form the store never verified is as easy for the samples to agree on as a stored one:
    ``cerlla parse``'s confidence is the beam's agreement times :meth:`GroundedParser.nearness`,
    1 near the stored forms, ``CHECK_DISTANCE / edits`` beyond, 0 where no stored form has as
    many slots; a parser that reads no analogies leaves the agreement as it is."""
    from cerlla.parser.analogy import CHECK_DISTANCE
    from cerlla.parser.grounding import GroundedParser
    from cerlla.parser.run import RunParser
    from cerlla.wvf.checkpoint import load_wvf

    analogy = GroundedParser(grounded.parser, grounded.signature, analogy=True)
    far, unlike = "pick up a key that is neither red nor green", "pick up a ball or a box that is not red or green"
    assert analogy.nearness("pick up a red key") == 1.0 == analogy.nearness("fetch a green key or a ball")
    edits = analogy.analogies().nearest_reading(far)[1]
    assert edits > CHECK_DISTANCE and analogy.nearness(far) == CHECK_DISTANCE / edits
    assert analogy.analogies().nearest_reading(unlike) is None and analogy.nearness(unlike) == 0.0
    assert grounded.nearness(far) == 1.0                                   # no analogies read
    wvf = load_wvf(None)
    rows = RunParser(analogy, analogy.store).parse([far, unlike, "pick up a red key"], wvf, beam=6)
    for row, instruction in zip(rows, (far, unlike, "pick up a red key")):
        assert row["agreement"] is not None
        assert row["confidence"] == round(row["agreement"] * analogy.nearness(instruction), 2)
    assert rows[1]["confidence"] == 0.0
    plain = RunParser(grounded, grounded.store).parse([far], wvf, beam=6)[0]
    assert plain["confidence"] == plain["agreement"]
