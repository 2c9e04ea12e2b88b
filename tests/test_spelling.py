"""How the learner writes a verified goal set down: every order of the operands, the sentence's
order of the words the symbols tie to first."""

from cerlla.domain.expression import canonical, parse
from cerlla.parser.spelling import in_sentence_order, inversions, spellings

TIES = {"blue": "Symbol_2", "key": "Symbol_3", "green": "Symbol_8", "box": "Symbol_5"}


def test_spellings_are_every_order_of_each_text_printed_one_way():
    texts = ["(Symbol_2 & Symbol_3) | (Symbol_8 & Symbol_5)", "(Symbol_2 | Symbol_5) & (Symbol_8 | Symbol_3)"]
    written = spellings(texts)
    assert written[0] == "Symbol_2 & Symbol_3 | Symbol_8 & Symbol_5"          # the fewest parentheses
    assert len(written) == 16                                                  # 8 orders of each
    assert {canonical(parse(w)) for w in written} == {canonical(parse(t)) for t in texts}


def test_inversions_count_symbol_pairs_against_the_words_order():
    sentence = "pick up a blue key or a green box"
    assert inversions(sentence, "Symbol_2 & Symbol_3 | Symbol_8 & Symbol_5", TIES) == 0
    assert inversions(sentence, "Symbol_3 & Symbol_2 | Symbol_8 & Symbol_5", TIES) == 1
    assert inversions(sentence, "Symbol_8 & Symbol_5 | Symbol_3 & Symbol_2", TIES) == 5
    assert inversions(sentence, "Symbol_7 & Symbol_3 | Symbol_2", TIES) == 1   # Symbol_7 ties to no word
    assert inversions("pick up anything", "Symbol_3 & Symbol_2", TIES) == 0      # no tied word: no order


def test_the_sentence_order_keeps_the_binding_of_each_colour_to_its_type():
    """'a blue key or a green box': of the 16 spellings of its two shortest forms, only the one
    that reads like the sentence is left (the other form mixes the pairs: blue | box)."""
    sentence = "could you get a blue key or a green box"
    written = spellings(["(Symbol_8 & Symbol_5) | (Symbol_3 & Symbol_2)", "(Symbol_2 | Symbol_5) & (Symbol_8 | Symbol_3)"])
    assert in_sentence_order(sentence, written, TIES) == ["Symbol_2 & Symbol_3 | Symbol_8 & Symbol_5"]
    assert in_sentence_order(sentence, written, {}) == written                 # nothing tied yet: all stay
