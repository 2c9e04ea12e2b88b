"""How a verified goal set is written down: one spelling per meaning, in the sentence's order.

A goal set has many equally short spellings: the orders of the operands of ``&`` and ``|``
(``Symbol_2 & Symbol_6`` or ``Symbol_6 & Symbol_2``) and, over this domain's objects, other
shapes (``a & b | c & d`` selects what ``(a | d) & (c | b)`` does when ``a``, ``c`` are colours and
``b``, ``d`` types).  Examples of one form written in many ways teach a parser little that carries
to new sentences, and the binding of each colour to its type least of all.  So the learner keeps
the spelling whose symbols come in the order of the words they tie to (the store's
:meth:`~cerlla.parser.store.ExampleStore.word_symbols`: learnt from verified examples, the symbol
map stays hidden), and among those the fine-tuned model's likeliest.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from cerlla.domain.expression import fold, parse, reorderings, to_string


def spellings(texts: Sequence[str]) -> list[str]:
    """Every order of the operands of each of ``texts`` (:func:`reorderings`), printed with the
    fewest parentheses; each text's own order first."""
    return list(dict.fromkeys(to_string(order) for text in texts for order in reorderings(parse(text))))


def inversions(instruction: str, text: str, ties: Mapping[str, str]) -> int:
    """How far ``text``'s symbols are from the order of their words in ``instruction``: the pairs
    of symbols (in the text's order) whose tied words come in the other order.  ``ties``:
    ``{word: symbol}``; a symbol with no tied word in the instruction is not counted."""
    first: dict[str, int] = {}
    for position, word in enumerate(instruction.split()):
        if word in ties:
            first.setdefault(ties[word], position)
    order = fold(parse(text), lambda name: [first[name]] if name in first else [], lambda x: x,
                 list.__add__, list.__add__)
    return sum(a > b for i, a in enumerate(order) for b in order[i + 1:])


def in_sentence_order(instruction: str, texts: Sequence[str], ties: Mapping[str, str]) -> list[str]:
    """The ``texts`` with the fewest :func:`inversions`, in their order."""
    counts = [inversions(instruction, text, ties) for text in texts]
    return [text for text, count in zip(texts, counts) if count == min(counts)]

