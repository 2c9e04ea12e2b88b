"""The Boolean grammar: parsing, errors, evaluation, printing, canonical form."""

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cerlla.domain.attributes import ALL_GOALS, ATTRIBUTES, OBJECTS, attribute_mask
from cerlla.domain.expression import (
    MAX_DEPTH,
    MAX_LENGTH,
    SYMBOLS,
    And,
    ExpressionError,
    Not,
    Or,
    Var,
    canonical,
    equivalent,
    evaluate,
    extract_candidates,
    fold,
    length,
    operands_of,
    parse,
    reorderings,
    to_string,
)

MAP = dict(zip(SYMBOLS, ATTRIBUTES))


def trees(names=SYMBOLS):
    leaves = st.sampled_from(names).map(Var)
    return st.recursive(leaves, lambda sub: st.one_of(
        sub.map(Not), st.tuples(sub, sub).map(lambda p: And(*p)), st.tuples(sub, sub).map(lambda p: Or(*p))),
        max_leaves=12)


def test_precedence_not_over_and_over_or():
    assert parse("~a_x | b & c".replace("a_x", "red").replace("b", "key").replace("c", "ball")) == \
        Or(Not(Var("red")), And(Var("key"), Var("ball")))


def test_and_or_are_left_associative_and_whitespace_is_free():
    assert parse("Symbol_0&Symbol_1 &\n\tSymbol_2") == And(And(Var("Symbol_0"), Var("Symbol_1")), Var("Symbol_2"))


def test_paper_examples_parse():
    for text in ["Symbol_0 &Symbol_7", "(Symbol_0 & Symbol_1) | (~Symbol_2 & Symbol_4) | ~Symbol_5",
                 "~Symbol_4 & ~Symbol_0"]:
        assert parse(text, SYMBOLS)


@pytest.mark.parametrize("text, problem, position", [
    ("", "empty expression", 0),
    ("   ", "empty expression", 3),
    ("Symbol_9", "unknown symbol 'Symbol_9'", 0),
    ("Symbol_1 & red", "unknown symbol 'red'", 11),
    ("(Symbol_1 & Symbol_2", "'(' at position 0 is never closed", 20),
    ("Symbol_1)", "')' closes nothing", 8),
    ("Symbol_1 &", "dangling operator '&'", 10),
    ("~", "dangling operator '~'", 1),
    ("& Symbol_1", "operator '&' is missing its left operand", 0),
    ("Symbol_1 Symbol_2", "unexpected 'Symbol_2' after a complete expression", 9),
    ("Symbol_1 + Symbol_2", "unexpected character '+'", 9),
    ("()", "')' where an operand was expected", 1),
    ("Symbol_1 and Symbol_2", "unexpected 'and' after a complete expression (write 'and' as &)", 9),
    ("not Symbol_1", "unknown symbol 'not' (expected Symbol_0..Symbol_8; write 'not' as ~)", 0),
    ("symbol_1", "unknown symbol 'symbol_1' (expected Symbol_0..Symbol_8)", 0),
    ("Symbol_2 & (Symbol_1 or Symbol_3)", "unexpected 'or' (write 'or' as |)", 21),
    ("(Symbol_1 Symbol_2)", "unexpected 'Symbol_2': an operator or the ')' of '(' at position 0 was expected", 10),
])
def test_bad_input_names_problem_and_position(text, problem, position):
    with pytest.raises(ExpressionError) as err:
        parse(text, SYMBOLS)
    assert problem in str(err.value)
    assert err.value.position == position
    assert f"at position {position}" in str(err.value)


def test_limits_on_length_and_depth():
    with pytest.raises(ExpressionError, match=f"longer than {MAX_LENGTH}"):
        parse(" | ".join(["Symbol_0"] * 100))
    with pytest.raises(ExpressionError, match=f"deeper than {MAX_DEPTH}"):
        parse("~" * (MAX_DEPTH + 2) + "Symbol_0")
    assert parse("~" * MAX_DEPTH + "Symbol_0")


def test_ground_truth_evaluation():
    assert evaluate(parse("yellow & box")) == 1 << OBJECTS.index(("yellow", "box"))
    assert evaluate(parse("~red")) == ALL_GOALS & ~attribute_mask("red")
    assert bin(evaluate(parse("~red & ~key"))).count("1") == 10


def test_symbols_need_a_map():
    with pytest.raises(KeyError, match="Symbol_3"):
        evaluate(parse("Symbol_3"))


def test_length_counts_operands_and_operators():
    assert length(parse("Symbol_0")) == 1
    assert length(parse("~Symbol_0 & (Symbol_1)")) == 4
    assert length(parse("((Symbol_0))")) == length(parse("Symbol_0"))


@given(trees())
def test_print_parse_round_trip(tree):
    assert parse(to_string(tree)) == tree


@given(trees())
def test_evaluation_equals_brute_force_truth_table(tree):
    def truth(node, obj):
        if isinstance(node, Var):
            return MAP[node.name] in obj
        if isinstance(node, Not):
            return not truth(node.operand, obj)
        a, b = truth(node.left, obj), truth(node.right, obj)
        return a and b if isinstance(node, And) else a or b

    expected = sum(1 << i for i, obj in enumerate(OBJECTS) if truth(tree, obj))
    assert evaluate(tree, MAP) == expected


@given(trees())
@settings(max_examples=60)
def test_canonical_form_is_equivalent_and_idempotent(tree):
    c = canonical(tree)
    names = sorted(operands_of(tree) | operands_of(c))
    for values in itertools.product([False, True], repeat=len(names)):
        env = dict(zip(names, values))
        def truth(node, env=env):
            if isinstance(node, Var):
                return env[node.name]
            if isinstance(node, Not):
                return not truth(node.operand)
            return (truth(node.left) and truth(node.right)) if isinstance(node, And) else (truth(node.left) or truth(node.right))
        assert truth(c) == truth(tree)
    assert canonical(c) == c


@given(trees())
@settings(max_examples=60)
def test_reorderings_are_the_same_formula_with_the_own_order_first(tree):
    def leaves(node):
        return fold(node, lambda name: [name], lambda x: x, list.__add__, list.__add__)

    orders = reorderings(tree)
    assert leaves(orders[0]) == leaves(tree) and len(set(orders)) == len(orders) <= 24
    assert all(canonical(order) == canonical(tree) for order in orders)
    assert all(length(order) == length(tree) for order in orders)


def test_reorderings_permute_each_run_of_one_operator():
    a, b, c, d = (Var(s) for s in SYMBOLS[:4])
    assert len(reorderings(And(And(a, b), c))) == 6                  # a & b & c: one run of three
    assert len(reorderings(Or(And(a, b), And(c, d)))) == 8           # 2 disjuncts x 2 x 2
    assert reorderings(Not(Or(a, b))) == [Not(Or(a, b)), Not(Or(b, a))]
    assert len(reorderings(Or(And(a, b), And(c, d)), limit=3)) == 3


def test_equivalent_expressions_share_a_canonical_form():
    pairs = [("~(Symbol_0 & Symbol_1)", "~Symbol_1 | ~Symbol_0"),
             ("Symbol_0 | Symbol_0 & Symbol_1", "Symbol_0"),
             ("Symbol_0 & (Symbol_1 | Symbol_2)", "Symbol_0 & Symbol_2 | Symbol_1 & Symbol_0"),
             ("Symbol_3 | ~Symbol_3", "Symbol_5 | ~Symbol_5"),
             ("~~Symbol_2", "Symbol_2")]
    for a, b in pairs:
        assert canonical(parse(a)) == canonical(parse(b)), (a, b)
    assert not equivalent(parse("Symbol_0 & Symbol_1"), parse("Symbol_0 | Symbol_1"))


@given(st.text(alphabet=st.sampled_from(list("Symbol_0123456789 ~&|()xred\n")), max_size=80) | st.text(max_size=40))
def test_random_strings_raise_only_expression_error(text):
    try:
        tree = parse(text)
    except ExpressionError as err:
        assert 0 <= err.position <= len(text)
    else:
        assert parse(to_string(tree)) == tree


def test_extraction_rule_for_model_replies():
    reply = '1. Symbol_0 & Symbol_1\n2) "~Symbol_2",\n- `Symbol_3 | Symbol_4`\n\n* Symbol_5;'
    assert extract_candidates(reply) == ["Symbol_0 & Symbol_1", "~Symbol_2", "Symbol_3 | Symbol_4", "Symbol_5"]
    assert extract_candidates('["Symbol_0", "~Symbol_1"]') == ["Symbol_0", "~Symbol_1"]
    # Words around an expression are not taken off: the candidate stays bad input.
    [candidate] = extract_candidates("The answer is Symbol_0 & Symbol_1")
    with pytest.raises(ExpressionError, match="unknown symbol 'The'"):
        parse(candidate, SYMBOLS)
