"""The `cerlla` command end to end, in subprocesses, on tiny settings."""

import json
import os
import shutil
import subprocess
import sys

import pytest

from cerlla.io import moved_with_run
from cerlla.wvf.checkpoint import random_symbol_map, save_wvf
from cerlla.wvf.network import WVFNetwork


def cerlla(*args, check=True, cwd=None):
    proc = subprocess.run([sys.executable, "-m", "cerlla.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env={"SDL_VIDEODRIVER": "dummy", "PATH": "/usr/bin:/bin"})
    if check and proc.returncode != 0:
        raise AssertionError(proc.stderr)
    return proc


@pytest.fixture(scope="module")
def wvf_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("wvf")
    save_wvf(path, WVFNetwork(channels=4, hidden=8), random_symbol_map(0), pretrain_steps=10, seed=0)
    return path


def test_tasks_json():
    tasks = json.loads(cerlla("tasks", "--json").stdout)
    assert len(tasks) == 162
    assert tasks[0] == {"instruction": "pick up a red key", "expression": "red & key", "goals": [["red", "key"]]}


FLAG_FAULTS = [["learn", "--seed", "-1"], ["pretrain", "--steps", "0"], ["train-baseline", "--channels", "0"],
               ["experiment", "simultaneous", "--jobs", "0"], ["ablation", "--steps", "-5"], ["parse", "-", "pick up a key"],
               ["bench", "env", "--num-envs", "0"]]
"""A bad flag of each command that trains or loads a model (``parse``: standard input and an instruction)."""


def test_the_command_line_checks_flags_and_lists_tasks_without_loading_torch():
    """Every command's flags are read and checked, and ``cerlla tasks`` answers, before torch is
    imported (seconds sooner: torch alone takes several to import): the help of every command is
    built, each bad flag is refused with exit status 2 and its message, and torch is not loaded."""
    code = ("import argparse, contextlib, io, json, sys\n"
            "from cerlla.cli import build_parser, main\n"
            "def status(argv):\n"
            "    try:\n        return main(argv)\n"
            "    except SystemExit as exit:\n        return exit.code\n"
            "def helps(parser):\n"
            "    parser.format_help()\n"
            "    for action in parser._actions:\n"
            "        if isinstance(action, argparse._SubParsersAction):\n"
            "            for sub in action.choices.values():\n                helps(sub)\n"
            "helps(build_parser())\n"
            f"codes = [status(argv) for argv in {FLAG_FAULTS!r}]\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    codes.append(status(['tasks']))\n"
            "print(json.dumps({'codes': codes, 'torch': 'torch' in sys.modules}))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(proc.stdout.splitlines()[-1]) == {"codes": [2] * len(FLAG_FAULTS) + [0], "torch": False}
    assert len([line for line in proc.stderr.splitlines() if ": error: " in line]) == len(FLAG_FAULTS)


def test_explain_uses_the_hidden_map(wvf_dir):
    smap = random_symbol_map(0)
    key_symbol = next(s for s, a in smap.items() if a == "key")
    out = json.loads(cerlla("explain", f"~{key_symbol}", "--wvf", str(wvf_dir), "--json").stdout)
    assert len(out["goals"]) == 12 and all(g[1] != "key" for g in out["goals"])


def test_evaluate_json_has_every_field(wvf_dir):
    out = json.loads(cerlla("evaluate", "--wvf", str(wvf_dir), "--oracle", "--episodes", "1", "--json").stdout)
    assert set(out["basis"]) == {"red", "green", "blue", "purple", "yellow", "grey", "key", "ball", "box"}
    assert len(out["tasks"]) == 162 and out["pretrain_steps"] == 10
    assert 0.0 <= out["mean"] <= 1.0


@pytest.mark.slow
def test_exact_wvfs_solve_the_basis_tasks_where_the_tiny_checkpoint_cannot(wvf_dir):
    """``--exact`` swaps the checkpoint's networks for value iteration: the ceiling of the episodes."""
    args = ("evaluate", "--wvf", str(wvf_dir), "--episodes", "3", "--json")
    exact, learned = (json.loads(cerlla(*args, *extra).stdout) for extra in (("--exact",), ()))
    assert exact["exact"] and not learned["exact"]
    assert exact["mean"] >= 0.85 and exact["mean"] > learned["mean"]


def test_render_writes_a_gif(wvf_dir, tmp_path):
    gif = tmp_path / "e.gif"
    cerlla("render", "--wvf", str(wvf_dir), "--expression", "Symbol_0 & ~Symbol_1",
           "--task", "pick up a red key", "--out", str(gif))
    assert gif.read_bytes()[:3] == b"GIF"


def test_bad_expression_is_a_clear_error(wvf_dir):
    proc = cerlla("explain", "Symbol_1 &", "--wvf", str(wvf_dir), check=False)
    assert proc.returncode == 2 and "dangling operator '&'" in proc.stderr and "position 10" in proc.stderr


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    proc = cerlla("evaluate", "--wvf", str(tmp_path / "none"), check=False)
    assert proc.returncode == 2 and "no checkpoint" in proc.stderr


def test_bench_env_json():
    out = json.loads(cerlla("bench", "env", "--json", "--seconds", "0.2", "--num-envs", "8").stdout)
    assert out["num_envs"] == 8
    bound = out["copy_bound_frames_per_s"]
    assert bound > out["vector_steps_per_s"] > out["minigrid_steps_per_s"] > 0      # copying a frame is the floor
    for name in ("minigrid", "vector", "vector_view", "symbolic"):
        assert out[f"{name}_of_bound"] == pytest.approx(out[f"{name}_steps_per_s"] / bound, abs=1e-4)


@pytest.mark.slow
def test_bench_baseline_times_an_update_at_each_width():
    out = json.loads(cerlla("bench", "baseline", "--json", "--channels", "8,16", "--updates", "2").stdout)
    assert [r["channels"] for r in out] == [8, 16] and {r["view"] for r in out} == {"room"}
    assert all(r["update_ms"] > 0 and r["collect_ms"] > 0 and r["batch"] == 64 for r in out)
    out = json.loads(cerlla("bench", "baseline", "--json", "--channels", "8", "--updates", "2", "--view",
                            "egocentric").stdout)
    assert out[0]["view"] == "egocentric" and out[0]["update_ms"] > 0


@pytest.mark.slow
def test_bench_parse_times_the_beam_and_both_ways_of_fine_tuning():
    """The local model's latency and its fine-tuning costs, each a positive time (the speed itself
    is the benchmark's to report, not a test's to assert)."""
    out = json.loads(cerlla("bench", "parse", "--json", "--beam", "2", "--repeats", "2",
                            "--finetune-repeats", "1").stdout)
    for key in ("beam_median_s", "greedy_median_s", "finetune_step_cached_s", "finetune_step_whole_model_s",
                "check_16_teacher_forced_s", "check_16_greedy_decoding_s"):
        assert out[key] > 0, key
    assert out["finetune_layers"] == 6 and out["instructions"] == 2


def test_parse_examples_audits_a_runs_store_against_its_tasks(tmp_path):
    """Each verified example's goals, read off the composed WVF's values, against its task's."""
    from cerlla.parser.run import STATE_TYPES
    from cerlla.parser.store import Example, ExampleStore
    from cerlla.wvf.checkpoint import load_wvf

    inverse = {a: s for s, a in load_wvf().symbol_map.items()}
    store = ExampleStore(tmp_path / "examples.jsonl")
    store.add(Example("pick up a red key", f"{inverse['red']} & {inverse['key']}", 0.99, 500))
    store.add(Example("pick up a box that is not red", inverse["box"], 0.93, 900))   # a box, red ones too
    store.add(Example("pick up a key or a red object", inverse["key"], 0.97, 1400))  # keys only
    store.add(Example("grab a red key", f"{inverse['red']} & {inverse['key']}", 1.0, 1500, vouched=True))
    state = {key: kind() if isinstance(kind, type) else 0 for key, kind in STATE_TYPES.items()}
    (tmp_path / "state.json").write_text(json.dumps({**state, "config": {"wvf": None}}))
    rows = json.loads(cerlla("parse", "--examples", "--run", str(tmp_path), "--json").stdout)
    assert [(r["instruction"], r["relation"], r["right"], r["vouched"]) for r in rows] == [
        ("pick up a red key", "exact", True, False), ("pick up a box that is not red", "broader", False, False),
        ("pick up a key or a red object", "narrower", False, False), ("grab a red key", None, None, True)]
    assert rows[0]["goals"] == [["red", "key"]] and len(rows[1]["goals"]) == 6
    text = cerlla("parse", "--examples", "--run", str(tmp_path)).stdout
    assert "(WRONG goals: narrower)" in text
    assert "'grab a red key' -> " in text and text.split("'grab a red key' -> ")[1].split("\n")[0].endswith("vouched")
    assert "trained on: 1 of 3 select exactly their task's goals; of the rest 1 narrower, 1 broader, 0 other" in text


def test_a_run_started_with_relative_paths_is_read_from_any_directory(tmp_path, monkeypatch):
    """A run records its task file, WVFs and --start-from absolute (``LearnConfig.effective``, as
    ``cerlla learn`` saves them), so ``cerlla parse --run`` from another directory reads its tasks
    and WVFs, not files of that name there; a resume of a run that recorded them relative still matches."""
    from dataclasses import asdict

    from cerlla.parser.protocol import RESUME_KEYS, LearnConfig, absolute_paths
    from cerlla.parser.run import STATE_TYPES, run_config
    from cerlla.parser.store import Example, ExampleStore
    from cerlla.wvf.checkpoint import default_wvf_dir, load_wvf

    where, elsewhere = tmp_path / "project", tmp_path / "elsewhere"
    (where / "runs" / "run").mkdir(parents=True)
    elsewhere.mkdir()
    (where / "mine.json").write_text(json.dumps([{"instruction": "fetch a crimson key", "goals": [["red", "key"]]}]))
    (where / "wvf").symlink_to(default_wvf_dir())
    monkeypatch.chdir(where)
    cfg = LearnConfig(family="mine.json", wvf="wvf", start_from="runs/before", out="runs/run").effective()
    assert (cfg.family, cfg.wvf, cfg.start_from) == (str(where / "mine.json"), str(where / "wvf"),
                                                     str(where / "runs" / "before"))
    old = {**asdict(cfg), "family": "mine.json", "wvf": "wvf", "start_from": "runs/before"}   # a record before
    assert all({**old, **absolute_paths(old)}[k] == getattr(cfg, k) for k in RESUME_KEYS)
    inverse = {a: s for s, a in load_wvf(default_wvf_dir()).symbol_map.items()}
    ExampleStore(where / "runs" / "run" / "examples.jsonl").add(
        Example("fetch a crimson key", f"{inverse['red']} & {inverse['key']}", 0.99, 500))
    state = {key: kind() if isinstance(kind, type) else 0 for key, kind in STATE_TYPES.items()}
    (where / "runs" / "run" / "state.json").write_text(json.dumps({**state, "config": asdict(cfg)}))
    rows = json.loads(cerlla("parse", "--examples", "--run", str(where / "runs" / "run"), "--json",
                             cwd=elsewhere).stdout)
    assert [(r["instruction"], r["relation"], r["goals"]) for r in rows] == [
        ("fetch a crimson key", "exact", [["red", "key"]])]
    moved = tmp_path / "moved"                         # the checkout moved, its runs with it
    shutil.copytree(where, moved, symlinks=True)
    (where / "wvf").unlink()                           # what the run recorded is gone from where it was
    (where / "mine.json").unlink()
    found = run_config(moved / "runs" / "run")
    assert (found.family, found.wvf) == (str(moved / "mine.json"), str(moved / "wvf"))
    rows = json.loads(cerlla("parse", "--examples", "--run", str(moved / "runs" / "run"), "--json",
                             cwd=elsewhere).stdout)
    assert [(r["instruction"], r["relation"]) for r in rows] == [("fetch a crimson key", "exact")]


def test_a_path_a_run_recorded_is_found_where_a_move_of_the_run_took_it(tmp_path):
    """Only a recorded path that is gone moves, and only to a place that exists; relative
    records and runs that did not move stay as they are."""
    from cerlla.parser.protocol import PATH_SETTINGS

    (tmp_path / "b" / "runs" / "r").mkdir(parents=True)
    (tmp_path / "b" / "mine.json").write_text("[]")
    (tmp_path / "kept.json").write_text("[]")
    a, b = tmp_path / "a", tmp_path / "b"
    saved = {"out": str(a / "runs" / "r"), "family": str(a / "mine.json"), "wvf": str(a / "gone"),
             "start_from": str(tmp_path / "kept.json"), "seed": 3}
    assert moved_with_run(saved, PATH_SETTINGS, b / "runs" / "r") == {**saved, "family": str(b / "mine.json")}
    assert moved_with_run(saved, PATH_SETTINGS, a / "runs" / "r") == saved
    assert moved_with_run({**saved, "out": "runs/r"}, PATH_SETTINGS, b / "runs" / "r") == {**saved, "out": "runs/r"}


@pytest.mark.slow
def test_parse_reads_instructions_from_standard_input_and_answers_each_as_given(tmp_path):
    """``cerlla parse -``: one answer a line of standard input (blank lines skipped), the same
    answers as the sentences given as arguments."""
    from cerlla.parser.run import STATE_TYPES
    from cerlla.parser.store import Example, ExampleStore
    from cerlla.wvf.checkpoint import load_wvf

    inverse = {a: s for s, a in load_wvf().symbol_map.items()}
    store = ExampleStore(tmp_path / "examples.jsonl")
    for colour, kind in (("red", "key"), ("blue", "ball"), ("red", "ball")):
        store.add(Example(f"pick up a {colour} {kind}", f"{inverse[colour]} & {inverse[kind]}", 0.99, 500))
    state = {key: kind() if isinstance(kind, type) else 0 for key, kind in STATE_TYPES.items()}
    config = {"wvf": None, "finetune": False, "analogy": True}            # in context, read by analogy
    (tmp_path / "state.json").write_text(json.dumps({**state, "config": config}))
    sentences = ["pick up a red key", "pick up a blue key", "zorp"]
    args = [sys.executable, "-m", "cerlla.cli", "parse", "--run", str(tmp_path), "--beam", "2", "--json"]
    streamed = subprocess.run([*args, "-"], input="\n".join([sentences[0], "", *sentences[1:]]) + "\n",
                              capture_output=True, text=True, check=True).stdout.splitlines()
    assert [json.loads(line) for line in streamed] == json.loads(cerlla(*args[3:], *sentences).stdout)
    assert [json.loads(line)["instruction"] for line in streamed] == sentences
    rows = [json.loads(line) for line in streamed]
    assert rows[0]["goals"] == [["red", "key"]] and rows[0]["verified"]   # as the store's example
    assert rows[1]["goals"] == [["blue", "key"]] and not rows[1]["verified"] and rows[1]["new_words"] == []
    assert rows[2]["expression"] is None and not rows[2]["verified"]       # names nothing the run learnt
    assert rows[2]["new_words"] == ["zorp"]
    text = subprocess.run([*args[:-1], "-"], input="fetch a blue key\n", capture_output=True, text=True,
                          check=True).stdout
    assert "new words: fetch" in text
    refused = cerlla("parse", "--run", str(tmp_path), "-", "pick up a red key", check=False)
    assert refused.returncode == 2 and "give it alone" in refused.stderr


def test_parse_names_a_directory_that_is_not_a_run(tmp_path):
    proc = cerlla("parse", "pick up a red ball", "--run", str(tmp_path), check=False)
    assert proc.returncode == 2
    assert "not a learning run" in proc.stderr and str(tmp_path) in proc.stderr


def test_learn_rejects_an_unknown_model(tmp_path):
    proc = cerlla("learn", "--llm", "nonsense", "--out", str(tmp_path), check=False)
    assert proc.returncode == 2 and "unknown --llm 'nonsense'" in proc.stderr


def test_cerlla_debug_shows_the_traceback_behind_the_one_line_error(tmp_path, capsys, monkeypatch):
    from cerlla.cli import DEBUG, main

    args = ["parse", "pick up a red ball", "--run", str(tmp_path)]
    assert main(args) == 2
    assert capsys.readouterr().err.startswith(f"cerlla parse: error: {tmp_path} is not a learning run")
    monkeypatch.setenv(DEBUG, "1")
    with pytest.raises(FileNotFoundError, match="is not a learning run"):
        main(args)


@pytest.mark.parametrize("args, message", [
    (("pretrain", "--steps", "0"), "argument --steps: must be at least 1, got 0"),
    (("pretrain", "--steps", "-1"), "argument --steps: must be at least 1, got -1"),
    (("pretrain", "--eval-every", "0"), "argument --eval-every: must be at least 1"),
    (("pretrain", "--checkpoint-every", "0"), "argument --checkpoint-every: must be at least 1"),
    (("evaluate", "--seed", "-1"), "argument --seed: must be at least 0, got -1"),
    (("learn", "--threshold", "1.5"), "argument --threshold: must be between 0 and 1"),
    (("pretrain", "--min-reward", "1"), "argument --min-reward: must be at most 0, got 1"),
    (("learn", "--temperature", "nan"), "argument --temperature: nan is not a number"),
    (("learn", "--steps", "ten"), "argument --steps: 'ten' is not an integer"),
])
def test_bad_numbers_are_refused_as_flags_are_parsed(args, message, capsys):
    from cerlla.cli import main

    with pytest.raises(SystemExit) as exit_:                # the command's own parser, in this process
        main(list(args))
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and "Traceback" not in err


def test_min_reward_takes_values_at_or_below_the_environments():
    from cerlla.cli import build_parser

    assert build_parser().parse_args(["pretrain", "--min-reward", "-1"]).min_reward == -1.0
    assert build_parser().parse_args(["pretrain"]).min_reward == 0.0


def test_the_tasks_listing_counts_each_goal_set(tmp_path, capsys):
    from cerlla.cli import main

    path = tmp_path / "mine.jsonl"
    path.write_text(json.dumps({"instruction": "the grey box", "expression": "grey & box"}) + "\n"
                    + json.dumps({"instruction": "any ball", "goals": [[c, "ball"] for c in ("red", "blue")]}) + "\n")
    assert main(["tasks", "--family", str(path)]) == 0
    rows = capsys.readouterr().out.splitlines()[1:]
    assert [row.split()[-2:] for row in rows] == [["1", "object"], ["2", "objects"]]
    assert "grey & box" in rows[0] and "(goals)" in rows[1]


@pytest.mark.slow
def test_tasks_of_a_file_and_the_oracle_on_them(wvf_dir, tmp_path):
    path = tmp_path / "mine.jsonl"
    path.write_text(json.dumps({"instruction": "grab a red or blue key", "goals": [["red", "key"], ["blue", "key"]]})
                    + "\n" + json.dumps({"instruction": "anything but a ball", "expression": "~ball"}) + "\n")
    tasks = json.loads(cerlla("tasks", "--family", str(path), "--json").stdout)
    assert [len(t["goals"]) for t in tasks] == [2, 12] and "expression" not in tasks[0]
    out = json.loads(cerlla("evaluate", "--wvf", str(wvf_dir), "--oracle", "--family", str(path), "--episodes", "1",
                            "--json").stdout)
    assert set(out["tasks"]) == {"grab a red or blue key", "anything but a ball"}
    assert len(json.loads(cerlla("tasks", "--family", "extended", "--json").stdout)) >= 1000
    path.write_text(json.dumps({"instruction": "a pink key", "goals": [["pink", "key"]]}) + "\n")
    proc = cerlla("tasks", "--family", str(path), check=False)
    assert proc.returncode == 2 and "line 1" in proc.stderr and "unknown colour 'pink'" in proc.stderr


@pytest.mark.slow
def test_an_existing_run_is_never_emptied_without_resume_or_overwrite(tmp_path):
    """`learn --llm foo --out DIR` on a run's directory used to empty it before failing; now an
    existing run is refused before anything is touched, whatever else is wrong."""
    run = tmp_path / "run"
    run.mkdir()
    for name in ("examples.jsonl", "state.json", "log.csv"):
        (run / name).write_text("kept\n")
    for extra in ((), ("--llm", "foo")):
        proc = cerlla("learn", "--out", str(run), *extra, check=False)
        assert proc.returncode == 2 and "holds a run" in proc.stderr and "--overwrite" in proc.stderr
    assert all((run / n).read_text() == "kept\n" for n in ("examples.jsonl", "state.json", "log.csv"))
    proc = cerlla("learn", "--out", str(run), "--resume", "--overwrite", check=False)
    assert proc.returncode == 2 and "give one of them" in proc.stderr
    afile = tmp_path / "afile"
    afile.write_text("x")
    proc = cerlla("pretrain", "--out", str(afile), check=False)
    assert proc.returncode == 2 and "is a file, not a directory" in proc.stderr
    proc = cerlla("train-baseline", "--out", str(run), check=False)
    assert proc.returncode == 2 and "holds a run (log.csv)" in proc.stderr


def test_a_run_directory_in_use_is_refused(tmp_path):
    from cerlla.io import claim_run_dir

    out = tmp_path / "run"
    out.mkdir()
    held = claim_run_dir(out)
    with pytest.raises(ValueError, match=rf"--out {out} is in use by process {os.getpid()}"):
        claim_run_dir(out)
    held.close()                                           # the owner ends: the directory is free
    claim_run_dir(out).close()
