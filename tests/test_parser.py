"""The parser's parts that need no language model: prompt, store, retrieval, candidates, validation."""


import json
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cerlla.domain.expression import evaluate, parse
from cerlla.domain.families import split_tasks
from cerlla.domain.tasks import TASKS, task_by_instruction
from cerlla.parser.parsers import top_level_prefixes
from cerlla.parser.prompt import SYSTEM_PROMPT, paper_messages
from cerlla.parser.search import grammar_search
from cerlla.parser.store import Example, ExampleStore
from cerlla.steps import StepCounter
from cerlla.wvf.checkpoint import load_wvf, random_symbol_map
from cerlla.wvf.evaluate import Validation, validate


def test_prompt_is_table_3():
    assert SYSTEM_PROMPT.startswith("We are going to map sentences to Boolean expressions. The Boolean expression "
                                    "variable Symbols are numbered 0 to 8, e.g. Symbol_0, Symbol_1... The operators "
                                    "are and : &, or : |, not : ~.")
    assert SYSTEM_PROMPT.endswith("Respond only with the list of Boolean expressions. Never say anything else.")
    examples = [(f"pick up thing {i}", f"Symbol_{i % 9}") for i in range(12)]
    messages = paper_messages("pick up a red object that is not a ball", examples)
    assert messages[0] == {"role": "system", "content": SYSTEM_PROMPT}
    assert [m["role"] for m in messages[1:]] == ["user", "assistant"] * 10 + ["user"]
    assert messages[-1]["content"] == "pick up a red object that is not a ball"
    assert messages[-3:-1] == [{"role": "user", "content": "pick up thing 0"},
                               {"role": "assistant", "content": "Symbol_0"}]  # the nearest sits last


def test_store_keeps_the_shorter_expression_and_persists(tmp_path):
    path = tmp_path / "examples.jsonl"
    store = ExampleStore(path)
    assert store.add(Example("pick up a red key", "Symbol_1 & Symbol_2 & Symbol_2", 0.95, 10))
    assert store.add(Example("pick up a red key", "Symbol_1 & Symbol_2", 0.93, 20))
    assert not store.add(Example("pick up a red key", "Symbol_2 & Symbol_1", 0.99, 30))  # not shorter
    assert not store.add(Example("pick up a red key", "Symbol_1 & Symbol_2 & ~~Symbol_2", 1.0, 40))
    assert store.examples["pick up a red key"].expression == "Symbol_1 & Symbol_2"
    again = ExampleStore(path)
    assert again.pairs() == store.pairs()
    assert len(path.read_text().splitlines()) == 2


def test_bm25_retrieves_the_nearest_instructions():
    store = ExampleStore()
    for i, t in enumerate(TASKS[::7]):
        store.add(Example(t.instruction, f"Symbol_{i % 9}", 1.0, 0))
    target = TASKS[::7][3].instruction
    assert store.retrieve(target, k=1)[0][0] == target
    near = store.retrieve("pick up a red key", k=3)
    assert len(near) == 3 and all("red" in i or "key" in i for i, _ in near)
    assert len(store.retrieve("pick up a red key", k=100)) == len(store)


def over_symbols(expression: str, symbol_of: dict[str, str]) -> str:
    """A ground-truth expression with each attribute written as its hidden symbol."""
    return re.sub(r"[a-z]+", lambda m: symbol_of[m.group()], expression)


def test_associated_symbols_tie_a_task_to_its_attributes_and_the_search_reaches_its_goals():
    """With the right examples of the 1- and 2-attribute tasks written over hidden symbols,
    every longer task's words tie to its colour's and type's symbols, and an expression of the
    grammar search over them selects exactly its goals; words spread over all symbols tie to none."""
    symbol_of = {attribute: symbol for symbol, attribute in random_symbol_map(3).items()}
    hidden = {symbol: attribute for attribute, symbol in symbol_of.items()}
    store = ExampleStore()
    for t in TASKS:
        if len(t.instruction.split()) <= 5:
            store.add(Example(t.instruction, over_symbols(t.expression, symbol_of), 1.0, 0))
    longer = [t for t in TASKS if len(t.instruction.split()) > 5]
    assert len(longer) == 162 - 18 - 6 - 3
    for t in longer:
        symbols = store.associated_symbols(t.instruction)
        assert {hidden[s] for s in symbols} == {a for a in t.expression.replace("~", " ").split() if a not in "&|"}
        assert t.goal_mask in {evaluate(parse(c), hidden) for c in grammar_search(symbols)}, t.instruction
    assert store.associated_symbols("pick up an object that is not") == []


def test_the_grammar_search_reaches_every_extended_task_from_its_own_symbols_fewest_literals_first():
    """No template: over the symbols of any task of the extended family (one to four of them, in
    any order), some expression of the search selects exactly its goals; expressions come with
    fewest literals first, and stronger symbols (earlier in the list) first within a size."""
    from cerlla.domain.expression import operands_of
    from cerlla.domain.extended import generate

    symbol_of = {attribute: symbol for symbol, attribute in random_symbol_map(7).items()}
    hidden = {symbol: attribute for attribute, symbol in symbol_of.items()}
    rng = np.random.default_rng(0)
    for g in generate()[::5]:
        symbols = sorted(operands_of(parse(over_symbols(g.task.expression, symbol_of))))
        symbols = [symbols[i] for i in rng.permutation(len(symbols))]
        assert g.task.goal_mask in {evaluate(parse(c), hidden) for c in grammar_search(symbols)}, g.task.instruction
    assert list(grammar_search(["Symbol_1"])) == ["Symbol_1", "~Symbol_1"]
    found = list(grammar_search(["Symbol_1", "Symbol_2", "Symbol_3", "Symbol_4", "Symbol_5"]))
    leaves = [len(operands_of(parse(c))) for c in found]
    assert leaves == sorted(leaves) and max(leaves) == 4
    pairs = [c for c, n in zip(found, leaves) if n == 2]
    assert pairs[0] == "Symbol_1 & Symbol_2" and pairs[-1].startswith("~Symbol_4") and "Symbol_5" in pairs[-1]
    assert not any("Symbol_5" in c for c, n in zip(found, leaves) if n > 2)    # wide: the first four only
    assert "~Symbol_1 & ~Symbol_2" in found and "(Symbol_1 & Symbol_2) | (Symbol_3 & ~Symbol_4)" in found


def test_substitutions_make_the_unseen_half_from_the_right_examples_of_the_other():
    """With the right examples of the training half over hidden symbols, the pairs made by
    swapping a word and its symbol for another of its kind are right (each selects exactly its
    task's goals), all of them unseen tasks, and most of the unseen half is made."""
    from cerlla.domain.tasks import task_by_instruction

    symbol_of = {attribute: symbol for symbol, attribute in random_symbol_map(5).items()}
    hidden = {symbol: attribute for attribute, symbol in symbol_of.items()}
    train, held_out = split_tasks("paper", "half", 0)
    store = ExampleStore()
    for t in train:
        store.add(Example(t.instruction, over_symbols(t.expression, symbol_of), 1.0, 0))
    assert {hidden[s] for s in store.word_symbols().values()} == set(hidden.values())
    made = store.substitutions()
    unseen = {t.instruction for t in held_out}
    assert {i for i, _ in made} <= unseen and len(made) >= 70
    for instruction, expression in made:
        assert evaluate(parse(expression), hidden) == task_by_instruction(instruction).goal_mask, instruction


def test_top_level_prefixes():
    assert top_level_prefixes("Symbol_1 & (Symbol_2 | Symbol_3) | ~Symbol_4") == [
        "Symbol_1", "Symbol_1 & (Symbol_2 | Symbol_3)", "Symbol_1 & (Symbol_2 | Symbol_3) | ~Symbol_4"]
    assert top_level_prefixes("~(Symbol_0 & Symbol_1)") == ["~(Symbol_0 & Symbol_1)"]


def test_half_split_is_seeded_and_disjoint():
    train, held = split_tasks("paper", "half", 3)
    assert len(train) == len(held) == 81
    assert not {t.instruction for t in train} & {t.instruction for t in held}
    assert split_tasks("paper", "half", 3) == (train, held) and split_tasks("paper", "half", 4) != (train, held)


@pytest.fixture(scope="module")
def wvf():
    return load_wvf()


def test_sequential_validation_gives_the_full_verdict_for_fewer_steps(wvf):
    """On the shipped WVFs: the verdict of early stopping equals that of all 100 episodes,
    at thresholds on both sides of each expression's true success rate."""
    inverse = {a: s for s, a in wvf.symbol_map.items()}
    task = task_by_instruction("pick up a red object that is not a key")
    right = parse(f"{inverse['red']} & ~{inverse['key']}")
    wrong = parse(f"{inverse['red']}")
    for tree in (right, wrong):
        full = StepCounter()
        _, wins, played, _ = validate(wvf.q_values, task, tree, 100, 0.0, 5, full, wvf.basis, stop_early=False)
        assert played == 100
        for threshold in (wins / 100, wins / 100 + 0.01, 0.92):
            quick, slow = StepCounter(), StepCounter()
            fast_verdict = validate(wvf.q_values, task, tree, 100, threshold, 5, quick, wvf.basis, stop_early=True)[0]
            full_verdict = validate(wvf.q_values, task, tree, 100, threshold, 5, slow, wvf.basis, stop_early=False)[0]
            assert fast_verdict == full_verdict == (wins >= np.ceil(threshold * 100 - 1e-9))
            assert quick["validate"] <= slow["validate"] == full["validate"]
    hopeless, quick, full = parse(f"~{inverse['red']}"), StepCounter(), StepCounter()
    assert validate(wvf.q_values, task, hopeless, 100, 0.92, 5, quick, wvf.basis)[:3] == (False, 0, 9)
    validate(wvf.q_values, task, hopeless, 100, 0.92, 5, full, wvf.basis, stop_early=False)
    assert quick["validate"] < full["validate"] / 5      # rejected by its first 9 losses
    assert validate(wvf.q_values, task, right, 100, 1.01, 5, StepCounter(), wvf.basis)[:3] == (False, 0, 0)


def test_curriculum_draws_the_fewest_words_plus_attempts_among_unsolved(tmp_path):
    """The draw order of the curriculum, with no language model involved."""
    from cerlla.parser.learn import Learner
    from cerlla.parser.protocol import LearnConfig

    learner = Learner.__new__(Learner)
    learner.cfg = LearnConfig(out=str(tmp_path))
    learner.train_tasks, learner.store = list(TASKS), ExampleStore()
    learner.rng, learner.attempts = np.random.default_rng(0), {}
    shortest = {t.instruction for t in TASKS if len(t.instruction.split()) == 4}
    assert {learner.draw_task().instruction for _ in range(30)} == shortest
    for instruction in shortest:
        learner.attempts[instruction] = 1                 # 4 words + 1 attempt ties with 5 words
    drawn = {learner.draw_task().instruction for _ in range(200)}
    assert shortest < drawn and all(len(i.split()) <= 5 for i in drawn)
    for t in TASKS:
        if len(t.instruction.split()) <= 5:
            learner.store.add(Example(t.instruction, "Symbol_0", 1.0, 0))
    assert all(len(learner.draw_task().instruction.split()) == 8 for _ in range(20))


def test_each_protocol_has_its_threshold_and_rollouts_and_explicit_ones_win():
    from cerlla.parser.protocol import (
        CERLLA_ADDITIONS,
        CERLLA_ROLLOUTS,
        CERLLA_THRESHOLD,
        PAPER_ROLLOUTS,
        PAPER_THRESHOLD,
        LearnConfig,
    )

    cerlla = LearnConfig().effective()
    assert (cerlla.threshold, cerlla.rollouts) == (CERLLA_THRESHOLD, CERLLA_ROLLOUTS) == (0.96, 50)
    paper = LearnConfig(protocol="paper").effective()
    assert (paper.threshold, paper.rollouts) == (PAPER_THRESHOLD, PAPER_ROLLOUTS) == (0.92, 100)
    assert not any(getattr(paper, name) for name in CERLLA_ADDITIONS)
    explicit = LearnConfig(protocol="paper", threshold=0.5, rollouts=20).effective()
    assert (explicit.threshold, explicit.rollouts) == (0.5, 20)


def test_a_passing_candidate_is_replaced_by_a_longer_one_that_loses_fewer_of_its_episodes(wvf, tmp_path):
    """The challenge: "a red object" mostly works for "an object that is not grey"; the right
    "~grey", longer, loses fewer of the same episodes and replaces it; a challenger that loses
    the episodes the best so far lost costs just those; with no loss to beat, nobody is tried."""
    from cerlla.parser.learn import Learner
    from cerlla.parser.protocol import LearnConfig

    inverse = {a: s for s, a in wvf.symbol_map.items()}
    task = task_by_instruction("pick up an object that is not grey")
    narrow, right, wrong = (parse(e) for e in (inverse["red"], f"~{inverse['grey']}",
                                               f"{inverse['red']} & {inverse['ball']}"))
    learner = Learner.__new__(Learner)
    learner.cfg = LearnConfig(out=str(tmp_path), challenge=True, rollouts=100).effective()
    learner.wvf, learner.counter, learner.seconds = wvf, StepCounter(), {"rollouts": 0.0}
    learner.progress, learner.challenges = (lambda line: None), {"steps": 0, "replaced": 0}
    learner.rollouts, learner.activity = 100, "learning"

    def full(tree):
        counter = StepCounter()
        return validate(wvf.q_values, task, tree, 100, 0.0, 7, counter, wvf.basis, stop_early=False), counter

    (narrow_full, _), (right_full, _), (wrong_full, wrong_steps) = full(narrow), full(right), full(wrong)
    assert wrong_full.wins < narrow_full.wins < right_full.wins
    lost = np.flatnonzero(narrow_full.outcomes == 0)
    assert 0 < len(lost) < 10 and (wrong_full.outcomes[lost] == 0).all()   # "a red ball" loses where "a red object" does
    trial = learner.validate(task, narrow, 0.9, 7, stop_on_pass=False)
    assert trial.passed and trial.played == 100 and (trial.outcomes == narrow_full.outcomes).all()
    before = challenged_from = learner.counter["validate"]
    assert learner.challenged(task, "narrow", trial, 7, [("wrong", wrong)]) == ("narrow", trial)
    assert learner.counter["validate"] - before < wrong_steps["validate"] / 5   # rejected on those few episodes
    text, kept = learner.challenged(task, "narrow", trial, 7, [("wrong", wrong), ("right", right)])
    assert text == "right" and (kept.outcomes == right_full.outcomes).all()
    assert learner.challenges["replaced"] == 1
    assert learner.challenges["steps"] == learner.counter["validate"] - challenged_from
    flawless = Validation(True, 100, 100, np.ones(100, dtype=np.int8))
    before = learner.counter["validate"]
    assert learner.challenged(task, "narrow", flawless, 7, [("right", right)]) == ("narrow", flawless)
    assert learner.counter["validate"] == before


def test_a_torn_last_line_is_dropped_and_reported_and_a_bad_line_is_named(tmp_path):
    """What a kill during an append leaves (half a line, no newline) costs that example only, is
    said, and leaves the file whole for the next append; any other bad line stops the load with
    the file, the line and what is wrong."""
    path = tmp_path / "examples.jsonl"
    good = json.dumps({"instruction": "pick up a key", "expression": "Symbol_1", "success": 1.0, "env_steps": 5})
    path.write_text(good + "\n" + good[:30])
    said = []
    store = ExampleStore(path, report=said.append)
    assert list(store.examples) == ["pick up a key"] and "line 2: a torn last line" in said[0]
    assert path.read_text() == good + "\n"
    store.add(Example("pick up a ball", "Symbol_2", 1.0, 9))
    assert len(ExampleStore(path).examples) == 2
    for bad, message in ((json.dumps(["x"]), "expected an object"),
                         (good[:-1] + ', "extra": 1}', "unknown key 'extra'"),
                         (json.dumps({"instruction": "x", "expression": "Symbol_1", "success": 1.0}), "missing key"),
                         (good.replace('"Symbol_1"', '"Symbol_1 &"'), "position"),
                         (good[:30], "not a verified example")):      # torn but not last: not a kill's mark
        path.write_text(good + "\n" + bad + "\n" + good + "\n")
        with pytest.raises(ValueError, match=f"examples.jsonl, line 2: .*{message}"):
            ExampleStore(path)



def test_a_reader_of_another_runs_store_leaves_its_file_as_it_is(tmp_path):
    """``read_only`` (`cerlla parse`, ``--start-from``): a torn last line is left out of what is
    read and said, the file keeps it for its run to mend, and what is added stays in memory."""
    path = tmp_path / "examples.jsonl"
    good = json.dumps({"instruction": "pick up a key", "expression": "Symbol_1", "success": 1.0, "env_steps": 5})
    path.write_text(good + "\n" + good[:30])
    said = []
    store = ExampleStore(path, report=said.append, read_only=True)
    assert list(store.examples) == ["pick up a key"] and "line 2: a torn last line" in said[0] and "left out" in said[0]
    assert store.add(Example("pick up a ball", "Symbol_2", 1.0, 9)) and "pick up a ball" in store
    assert path.read_text() == good + "\n" + good[:30]

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=6)
    | st.sampled_from(("pick up a key", "Symbol_3", "Symbol_3 &", "instruction", "expression")),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.sampled_from(
        ("instruction", "expression", "success", "env_steps", "config", "counter", "episodes", "other")),
        inner, max_size=4), max_leaves=10)


@settings(max_examples=400, deadline=None)
@given(st.lists(JSON_VALUES, min_size=1, max_size=3), st.booleans())
def test_fuzzed_run_stores_raise_only_value_errors_naming_the_line(tmp_path_factory, lines, torn):
    """``examples.jsonl`` of arbitrary JSON lines, the last maybe cut short: it loads, or a
    ValueError names the file and line; nothing else escapes."""
    path = tmp_path_factory.mktemp("store") / "examples.jsonl"
    text = "".join(json.dumps(line) + "\n" for line in lines)
    path.write_text(text[:-2] if torn and len(text) > 2 else text)
    try:
        ExampleStore(path, report=lambda line: None)
    except ValueError as err:
        assert str(err).startswith(f"{path}, line ")


@settings(max_examples=400, deadline=None)
@given(JSON_VALUES)
def test_fuzzed_run_states_raise_only_value_errors(tmp_path_factory, state):
    from cerlla.parser.run import read_state

    path = tmp_path_factory.mktemp("state") / "state.json"
    path.write_text(json.dumps(state))
    with pytest.raises(ValueError, match=str(path)):
        read_state(path)                                   # no fuzzed value is a whole run state


def test_a_state_saved_before_the_evaluation_memo_the_fine_tune_schedule_and_goal_labels_reads_with_defaults(tmp_path):
    from cerlla.parser.run import STATE_DEFAULTS, STATE_TYPES, read_state

    old = {key: (0.0 if kind == (int, float) else kind()) for key, kind in STATE_TYPES.items()
           if key not in STATE_DEFAULTS}
    path = tmp_path / "state.json"
    path.write_text(json.dumps(old))
    assert read_state(path) == {**old, "eval_rates": {}, "unfitted": [], "labels": {}, "readings": {},
                                "word_record": [], "wvf_sha256": ""}
    for record in ([{}], [{}, {"a": "1"}], [{}, {"a": True}], [[], {}]):
        path.write_text(json.dumps({**old, "word_record": record}))
        with pytest.raises(ValueError, match=r"state.json: 'word_record' is \[right marks, wrong marks\]"):
            read_state(path)


def test_the_word_record_vouches_once_each_word_was_read_right_enough_and_never_wrong():
    """``cerlla.parser.vouching``: every word of an instruction needs ``MIN_RECORD`` right marks;
    a word counts once a sentence; one wrong reading bars each of its words for good."""
    from cerlla.parser.vouching import MIN_RECORD, WordRecord

    record = WordRecord()
    for _ in range(MIN_RECORD - 1):
        record.mark("lift a red key", True)
    assert not record.vouches_for("lift a red key")
    record.mark("lift a red key", True)
    assert record.vouches_for("lift a red key") and record.vouches_for("a key")
    assert not record.vouches_for("lift a blue key")                       # "blue": never marked
    record.mark("a red or a blue ball", True)
    assert record.right["a"] == MIN_RECORD + 1 and record.right["blue"] == 1
    record.mark("lift a key that is not red", False)
    for _ in range(10):
        record.mark("lift a red key", True)
    assert not record.vouches_for("lift a red key") and not record.vouches_for("a key")


def test_a_vouched_example_says_so_in_the_store_and_others_keep_their_lines(tmp_path):
    """The store writes ``vouched`` only when true, reads it back, and refuses one that is not a
    true or false."""
    path = tmp_path / "examples.jsonl"
    store = ExampleStore(path)
    store.add(Example("pick up a key", "Symbol_1", 1.0, 5))
    store.add(Example("lift a key", "Symbol_1", 1.0, 9, vouched=True))
    first, second = (json.loads(line) for line in path.read_text().splitlines())
    assert "vouched" not in first and second["vouched"] is True
    again = ExampleStore(path).examples
    assert not again["pick up a key"].vouched and again["lift a key"].vouched
    path.write_text(json.dumps({**second, "vouched": 1}) + "\n")
    with pytest.raises(ValueError, match=r"line 1: .*'vouched' has the wrong type \(int; expected bool\)"):
        ExampleStore(path)


def test_a_fine_tuned_parser_is_checked_against_its_checksum_and_a_half_done_swap_is_undone(tmp_path):
    """What :meth:`Learner.save_parser` leaves: the weights and their SHA-256 beside them; one
    flipped byte is refused, and a kill between its two renames (only ``parser.old``) is
    recovered from."""
    from cerlla.io import CheckpointError, file_digest
    from cerlla.parser.run import PARSER_DIR, PARSER_WEIGHTS, parser_dir

    assert parser_dir(tmp_path) is None                               # no parser yet
    saved = tmp_path / PARSER_DIR
    saved.mkdir()
    weights = saved / PARSER_WEIGHTS
    weights.write_bytes(bytes(range(256)) * 64)
    (saved / f"{PARSER_WEIGHTS}.sha256").write_text(f"{file_digest(weights)}  {PARSER_WEIGHTS}\n")
    assert parser_dir(tmp_path) == saved
    saved.rename(tmp_path / f"{PARSER_DIR}.old")                      # killed between the renames
    assert parser_dir(tmp_path) == saved and weights.exists()
    data = bytearray(weights.read_bytes())
    data[1000] ^= 0x10
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"model.safetensors is damaged: its content \(model.safetensors.sha256\) does"):
        parser_dir(tmp_path)
    weights.unlink()
    with pytest.raises(CheckpointError, match="model.safetensors is missing"):
        parser_dir(tmp_path)


def test_start_from_a_folder_that_holds_no_run_is_refused_before_anything_is_written(tmp_path):
    from cerlla.parser.learn import Learner
    from cerlla.parser.protocol import LearnConfig

    with pytest.raises(ValueError, match="--start-from .*no examples.jsonl"):
        Learner(LearnConfig(out=str(tmp_path / "out"), start_from=str(tmp_path)), progress=lambda m: None)
    assert not (tmp_path / "out").exists()


def test_calibration_tells_how_well_a_confidence_ranks_right_parses_above_wrong(capsys):
    """AUROC as the share of (right, wrong) pairs ranked right, ties half; sure parses at 90% or
    more; rows without a task or a confidence left out; `cerlla parse` prints it after the counts."""
    from cerlla.cli import print_relations
    from cerlla.parser.run import calibration

    def row(confidence, right):
        return {"confidence": confidence, "right": right, "relation": None if right is None else
                "exact" if right else "other", "split": "new"}

    rows = [row(0.9, True), row(0.5, True), row(0.1, False), row(0.9, False), row(None, True), row(1.0, None)]
    assert calibration(rows) == {"right": 2, "wrong": 2, "right_mean": 0.7, "wrong_mean": 0.5,
                                 "auroc": 0.625, "sure": 2, "sure_right": 1}     # (1 + 0.5 + 1 + 0) / 4
    assert calibration([row(0.9, True)])["auroc"] is None and calibration([row(None, True)]) is None
    print_relations(rows)
    assert capsys.readouterr().out.splitlines()[-1] == \
        "confidence, of the 4 parses judged that have one: mean 70% on the right, 50% on the wrong (AUROC 0.625); " \
        "1 of the 2 at 90% or more are right"
