"""Task families: the extended generator's semantics and splits, task files and their errors."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cerlla.domain.attributes import ALL_GOALS, COLOURS, OBJECTS, TYPES
from cerlla.domain.expression import evaluate, parse
from cerlla.domain.extended import (
    FORMS,
    FRAMES,
    HELD_OUT_FORMS,
    HELD_OUT_WORDS,
    NOUNS,
    VERBS,
    generate,
    instances,
    split,
)
from cerlla.domain.families import TaskFileError, family_spec, family_tasks, load_tasks, split_tasks
from cerlla.domain.tasks import TASKS, Task, expression_of_goals


@pytest.fixture(scope="module")
def generated():
    return generate()


def test_each_forms_expression_agrees_with_its_predicate_on_all_18_objects():
    """The brute-force truth table: for every instance of every form, the objects the predicate
    accepts are exactly the goal set of the expression."""
    for form in FORMS:
        for slots in instances(form):
            truth = sum(1 << i for i, (c, t) in enumerate(OBJECTS) if form.predicate(c, t, slots))
            assert evaluate(parse(form.expression.format(**slots))) == truth, (form.name, slots)


def test_the_extended_family_is_large_varied_and_well_formed(generated):
    assert len(generated) >= 1000
    instructions = [g.task.instruction for g in generated]
    assert len(set(instructions)) == len(instructions)
    assert {g.form for g in generated} == {f.name for f in FORMS}
    assert {g.verb for g in generated} - {None} == set(VERBS)
    assert {g.noun for g in generated} - {None} == set(NOUNS)
    assert {g.frame for g in generated} == set(FRAMES)
    for g in generated:
        assert 0 < g.task.goal_mask < ALL_GOALS, g.task.instruction
        assert " a o" not in g.task.instruction and " a i" not in g.task.instruction   # "an object", "an item"
        assert "{" not in g.task.instruction
    two_colours = next(g for g in generated if g.form == "c or c" and "red or blue" in g.task.instruction)
    assert set(two_colours.task.goals) == {(c, t) for c in ("red", "blue") for t in TYPES}
    three = [g for g in generated if g.form == "t and neither c nor c"]
    assert all(len(g.task.goals) == 4 for g in three)     # a type, four colours left


def test_the_family_is_the_same_on_every_call(generated):
    assert [g.task for g in generate()] == [g.task for g in generated]


def test_splits_hold_out_what_they_say(generated):
    forms_train, forms_test = split("forms", generated)
    by_instruction = {g.task.instruction: g for g in generated}
    assert forms_test and all(by_instruction[t.instruction].form in HELD_OUT_FORMS for t in forms_test)
    assert not any(by_instruction[t.instruction].form in HELD_OUT_FORMS for t in forms_train)
    words_train, words_test = split("words", generated)
    assert words_test and all(by_instruction[t.instruction].words & set(HELD_OUT_WORDS) for t in words_test)
    assert not any(by_instruction[t.instruction].words & set(HELD_OUT_WORDS) for t in words_train)
    random_train, random_test = split("random", generated)
    assert len(random_test) == round(0.2 * len(generated)) and not set(random_train) & set(random_test)
    assert split("random", generated) == (random_train, random_test)
    assert split_tasks("extended", "forms", seed=5) == (forms_train, forms_test)
    with pytest.raises(ValueError, match="--family extended"):
        split_tasks("paper", "forms", seed=0)


@settings(max_examples=400, deadline=None)
@given(st.integers(min_value=1, max_value=ALL_GOALS))
def test_expression_of_goals_selects_exactly_those_goals(mask):
    assert evaluate(parse(expression_of_goals(mask))) == mask
    assert Task("x", mask=mask).tree == parse(expression_of_goals(mask))


def write_lines(path, lines):
    path.write_text("\n".join(line if isinstance(line, str) else json.dumps(line) for line in lines) + "\n")
    return path


def test_a_task_file_with_goals_and_expressions_loads(tmp_path):
    path = write_lines(tmp_path / "mine.jsonl", [
        {"instruction": "fetch the   red key", "goals": [["red", "key"]]},
        {"instruction": "anything but a ball", "expression": "~ball"},
        "",
        {"instruction": "a red or blue key", "expression": "(red | blue) & key",
         "goals": [["red", "key"], ["blue", "key"]]},
        {"instruction": "anything but a ball", "expression": "key | box"},       # the same goals again: kept once
    ])
    tasks = load_tasks(path)
    assert [t.instruction for t in tasks] == ["fetch the red key", "anything but a ball", "a red or blue key"]
    assert tasks[0].goals == [("red", "key")] and tasks[0].expression is None
    assert len(tasks[1].goals) == 12 and tasks[2].goal_mask == evaluate(parse("(red | blue) & key"))
    as_json = tmp_path / "mine.json"
    as_json.write_text(json.dumps([t.to_json() for t in tasks], indent=1))
    assert [t.goal_mask for t in load_tasks(as_json)] == [t.goal_mask for t in tasks]
    assert [t.goal_mask for t in family_tasks(str(as_json))] == [t.goal_mask for t in tasks]
    assert family_tasks("paper") == list(TASKS) and len(family_tasks("extended")) >= 1000


@pytest.mark.parametrize("line, message", [
    ({"instruction": "a pink key", "goals": [["pink", "key"]]}, "line 2 .*: goal 1 has the unknown colour 'pink'"),
    ({"instruction": "a red cat", "goals": [["red", "cat"]]}, "line 2 .*: goal 1 has the unknown type 'cat'"),
    ({"instruction": "nothing", "goals": []}, "line 2 .*non-empty list"),
    ({"instruction": "a red key", "goals": [["red"]]}, "line 2 .*goal 1 must be a \\[colour, type\\] pair"),
    ({"instruction": "bad", "expression": "red & "}, "line 2: the expression of 'bad' is invalid: .*position"),
    ({"instruction": "bad", "expression": "Symbol_1"}, "line 2: the expression of 'bad' is invalid"),
    ({"instruction": "none", "expression": "red & blue"}, "line 2: the expression 'red & blue' .* selects no object"),
    ({"instruction": "x", "expression": "red", "goals": [["blue", "key"]]}, "line 2: the goals and the expression"),
    ({"instruction": "x", "goal": [["red", "key"]]}, "line 2: unknown key 'goal'"),
    ({"goals": [["red", "key"]]}, "line 2: \"instruction\" must be a non-empty string"),
    ({"instruction": "x"}, "line 2: 'x' has neither"),
    (["instruction", "x"], "line 2: expected an object"),
    ('{"instruction": "x", "goals": [', "line 2: not valid JSON"),
    ({"instruction": "fetch a red key", "goals": [["blue", "key"]]}, "line 2: 'fetch a red key' is also at line 1 "
                                                                     "with another goal set"),
    ('{"instruction": "x", "goals": [["red", "box"]], "goals": [["blue", "key"]]}',
     "line 2: key 'goals' given twice in one object"),
    ({"instruction": "x\u0000y", "goals": [["red", "box"]]}, "line 2: .* holds the control character '\\\\x00'"),
    ({"instruction": "x", "expression": "red and box"}, "line 2: .*write 'and' as &"),
    ({"instruction": "x", "expression": "not red"}, "line 2: .*expected red, green, .*, box; write 'not' as ~"),
    ({"instruction": "x", "expression": "RED & box"}, "line 2: .*names are lower case: 'red'"),
])
def test_every_bad_entry_names_its_line_and_problem(tmp_path, line, message):
    path = write_lines(tmp_path / "bad.jsonl", [{"instruction": "fetch a red key", "goals": [["red", "key"]]}, line])
    with pytest.raises(TaskFileError, match=message):
        load_tasks(path)


def test_bad_files_are_named(tmp_path):
    with pytest.raises(TaskFileError, match="no such task file"):
        load_tasks(tmp_path / "missing.jsonl")
    (tmp_path / "empty.jsonl").write_text("\n")
    with pytest.raises(TaskFileError, match="holds no task"):
        load_tasks(tmp_path / "empty.jsonl")
    (tmp_path / "dict.json").write_text('{"instruction": "x"}')
    with pytest.raises(TaskFileError, match="holds a list of tasks"):
        load_tasks(tmp_path / "dict.json")
    (tmp_path / "entry.json").write_text(json.dumps([{"instruction": "x", "goals": [["red", "key"]]}, {"x": 1}]))
    with pytest.raises(TaskFileError, match="entry 2: unknown key 'x'"):
        load_tasks(tmp_path / "entry.json")


def test_files_as_editors_save_them_load_or_say_how_to_mend_them(tmp_path):
    """A byte-order mark, an upper-case .JSON, a list in a .txt file and ``"goals": null`` beside an
    expression load; a pretty-printed object in a JSONL file, bytes that are not UTF-8 and a
    misspelt family's name are refused with what to do."""
    entry = {"instruction": "get a red box", "goals": [["red", "box"]]}
    (tmp_path / "bom.jsonl").write_bytes(b"\xef\xbb\xbf" + json.dumps(entry).encode() + b"\r\n")
    (tmp_path / "upper.JSON").write_text(json.dumps([entry]))
    (tmp_path / "list.txt").write_text(json.dumps([entry], indent=2))
    for name in ("bom.jsonl", "upper.JSON", "list.txt"):
        assert [t.goals for t in load_tasks(tmp_path / name)] == [[("red", "box")]], name
    (tmp_path / "null.jsonl").write_text(json.dumps({"instruction": "a key", "goals": None, "expression": "key"}))
    assert len(load_tasks(tmp_path / "null.jsonl")[0].goals) == 6
    (tmp_path / "pretty.jsonl").write_text(json.dumps(entry, indent=2))
    with pytest.raises(TaskFileError, match="one JSON object over several lines; JSONL holds one whole object a line"):
        load_tasks(tmp_path / "pretty.jsonl")
    (tmp_path / "latin1.jsonl").write_bytes(json.dumps(entry).encode() + b"\n" + "caf\u00e9".encode("latin-1"))
    with pytest.raises(TaskFileError, match="latin1.jsonl, line 2: not UTF-8"):
        load_tasks(tmp_path / "latin1.jsonl")
    (tmp_path / "bom-latin1.jsonl").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "latin1.jsonl").read_bytes())
    with pytest.raises(TaskFileError, match="line 2: not UTF-8 \\(byte 0xe9\\)"):
        load_tasks(tmp_path / "bom-latin1.jsonl")
    (tmp_path / "typo.txt").write_text(json.dumps([entry, entry], indent=1).replace("}\n]", "},\n]"))
    with pytest.raises(TaskFileError, match="typo.txt, line 1: .*over several lines, the file breaks at line 20"):
        load_tasks(tmp_path / "typo.txt")
    (tmp_path / "twice.json").write_text('[{"instruction": "x", "goals": [["red", "box"]]}, '
                                         '{"instruction": "y", "goals": [["red", "box"]], "goals": [["red", "key"]]}]')
    with pytest.raises(TaskFileError, match="twice.json, entry 2: key 'goals' given twice"):
        load_tasks(tmp_path / "twice.json")
    (tmp_path / "wide.jsonl").write_bytes(json.dumps(entry).encode("utf-16"))
    with pytest.raises(TaskFileError, match="line 1: not UTF-8 .*looks like UTF-16"):
        load_tasks(tmp_path / "wide.jsonl")
    with pytest.raises(TaskFileError, match="unknown family 'papr' \\(did you mean 'paper'\\?\\)"):
        family_tasks("papr")
    assert family_spec("papr") == "papr" and family_spec("mine.jsonl").endswith("/mine.jsonl")


@settings(max_examples=300, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=8) |
                    st.sampled_from(COLOURS + TYPES + ("instruction", "goals", "expression")),
                    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
                        st.sampled_from(("instruction", "goals", "expression", "other")), inner, max_size=3),
                    max_leaves=8))
def test_fuzzed_entries_raise_only_task_file_errors(tmp_path_factory, entry):
    path = tmp_path_factory.mktemp("fuzz") / "t.jsonl"
    path.write_text(json.dumps(entry) + "\n")
    try:
        load_tasks(path)
    except TaskFileError:
        pass
