"""Experiments: trials as processes, resume after a kill, figures from saved logs alone."""

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cerlla.cli import main
from cerlla.domain.tasks import TASKS
from cerlla.experiments import (
    ExperimentConfig,
    combine,
    mean_and_interval,
    plot_experiment,
    run_experiment,
    success_by_breadth,
    trial_results,
)
from cerlla.trials import SUMMARY_FILE


def test_95_percent_interval_of_the_mean():
    values = np.array([[0.5, 1.0], [0.7, 1.0], [0.9, 1.0]])
    mean, half = mean_and_interval(values)
    assert np.allclose(mean, [0.7, 1.0])
    assert np.isclose(half[0], 4.303 * 0.2 / np.sqrt(3), rtol=1e-3) and half[1] == 0.0     # t(2) = 4.303
    assert mean_and_interval(values[:1])[1].tolist() == [0.0, 0.0]
    gaps = np.array([[0.5, np.nan], [0.7, 1.0], [0.9, 0.8]])              # NaN: no value there
    mean, half = mean_and_interval(gaps)
    assert np.allclose(mean, [0.7, 0.9])
    assert np.isclose(half[1], 12.706 * np.std([1.0, 0.8], ddof=1) / np.sqrt(2), rtol=1e-3)   # t(1) = 12.706
    forty = np.linspace(0.0, 1.0, 40)[:, None]                                                  # t(39) = 2.023
    assert np.isclose(mean_and_interval(forty)[1][0], 2.023 * np.std(forty, ddof=1) / np.sqrt(40), rtol=1e-3)
    joined = combine([(np.array([0.0, 10.0]), np.array([0.0, 1.0])), (np.array([0.0, 5.0]), np.array([0.2, 0.4]))])
    assert joined["steps"] == [0.0, 5.0, 10.0] and joined["trials"] == 2
    assert np.allclose(joined["mean"], [0.1, 0.45, 0.7])        # the shorter trial holds its last value
    cut = combine([(np.array([0.0, 10.0]), np.array([0.0, 1.0])), (np.array([0.0, 5.0]), np.array([0.2, 0.4]))],
                  running=[False, True])                             # a running trial is not held
    assert np.allclose(cut["mean"], [0.1, 0.45, 1.0]) and cut["trials"] == 2
    rates = combine([(np.array([0.0]), np.array([0.0])), (np.array([0.0]), np.array([0.1]))], bounds=(0.0, 1.0))
    assert rates["low"] == [0.0] and 0.05 < rates["high"][0] <= 1.0


def test_cerlla_and_a_baseline_are_compared_at_each_baseline_budget():
    """At the baseline's budgets and CERLLA's evaluation rounds, each agent is scored by its last
    evaluation at or before the budget; CERLLA has no score before its pretraining ends;
    "beats" needs CERLLA's whole interval above the baseline's."""
    from cerlla.experiments import compare_at_budgets, comparison_markdown

    def trial(x, y):
        return {"train": (np.array(x, float), np.array(y, float))}

    curves = {"cerlla": [trial([100, 152, 180], [0.0, 0.9, 0.99]), trial([100, 151, 170], [0.0, 0.85, 0.98])],
              "baseline": [trial([0, 50, 100, 150, 200], [0.1, 0.3, 0.5, 0.6, 0.7]),
                           trial([0, 50, 100, 150, 200], [0.1, 0.35, 0.55, 0.62, 0.72])]}
    rows = compare_at_budgets(curves, "train")
    assert [r["steps"] for r in rows] == [0, 50, 100, 150, 152, 180, 200]
    assert {r["baseline"] for r in rows} == {"baseline"}
    by_budget = {r["steps"]: r for r in rows}
    assert by_budget[50]["cerlla"] is None and not by_budget[50]["beats"]
    assert by_budget[150]["cerlla"]["mean"] == 0.0 and not by_budget[150]["beats"]    # 152 is after 150
    assert by_budget[152]["cerlla"]["mean"] == 0.875 and by_budget[152]["other"]["mean"] == 0.61
    assert by_budget[200]["cerlla"]["mean"] == 0.985 and by_budget[200]["beats"]       # holds its last value
    low, high = by_budget[152]["cerlla"]["low"], by_budget[152]["cerlla"]["high"]
    assert np.isclose(0.875 - low, 12.706 * np.std([0.9, 0.85], ddof=1) / np.sqrt(2), atol=1e-4) and high == 1.0
    assert by_budget[152]["beats"] == (low > by_budget[152]["other"]["high"])
    table = comparison_markdown(rows, "train")
    assert "| 200 | Baseline (GRU) | 71.0%" in table and "no score yet" in table
    assert compare_at_budgets({"baseline": curves["baseline"]}, "train") == []


def tiny(out, **kw):
    return ExperimentConfig(**{"kind": "heldout", "agents": "baseline", "trials": 2, "baseline_steps": 256,
                               "eval_every": 128, "eval_episodes": 1, "baseline_channels": 8, "jobs": 2,
                               "out": str(out), **kw})


@pytest.mark.slow
def test_a_heldout_experiment_runs_its_trials_and_draws_from_the_logs_alone(tmp_path, capsys, monkeypatch):
    result = run_experiment(tiny(tmp_path), progress=lambda _: None)
    assert result["baseline/train"]["trials"] == result["baseline/held_out"]["trials"] == 2
    breadth = success_by_breadth({"baseline": sorted((tmp_path / "baseline").glob("trial-*"))})
    for split in ("train", "held_out"):
        rows = breadth[f"baseline/{split}"]
        assert sum(r["tasks"] for r in rows.values()) == 81 and max(r["trials"] for r in rows.values()) == 2
        assert set(rows) <= {len(t.goals) for t in TASKS} and all(0 <= r["mean"] <= 1 for r in rows.values())
    assert "| 17 | " in (tmp_path / "breadth.md").read_text()
    trial = tmp_path / "baseline" / "trial-0"                       # `cerlla task-success`: one run, task by task
    assert main(["task-success", str(trial), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    _, saved = trial_results(trial, "baseline")
    assert [sum(r["split"] == s for r in rows) for s in ("train", "held_out")] == [81, 81]
    assert all(r["success"] == saved[r["split"]][TASKS[r["task"]].instruction] for r in rows)
    assert main(["task-success", str(tmp_path)]) == 2 and "holds no run" in capsys.readouterr().err
    for seed in (0, 1):
        run = tmp_path / "baseline" / f"trial-{seed}"
        assert json.loads((run / "summary.json").read_text())["env_steps"] == 256
        (run / "train_state.safetensors").unlink()                  # the figures need the logs only
    again = plot_experiment(tmp_path)
    assert again == result
    for name in ("success.png", "held_out.png", "summary.csv", "summary.json"):
        assert (tmp_path / name).stat().st_size > 0
    figures = tmp_path / "figures"                                  # agents of other experiments drawn together
    (figures / "baseline" / "trial-0").mkdir(parents=True)          # an OUT/AGENT named elsewhere is not read
    assert plot_experiment(figures, f"baseline={tmp_path}") == result
    assert json.loads((figures / "plot.json").read_text()) == {"relative_to": "plot directory",
                                                               "trials_from": {"baseline": ".."}}
    assert (figures / "held_out.png").stat().st_size > 0 and plot_experiment(figures) == result
    monkeypatch.chdir(figures / "baseline")                          # the saved sources hold from any directory
    assert plot_experiment(Path("..")) == result
    monkeypatch.chdir(tmp_path)
    (tmp_path / "baseline").rename(tmp_path / "gone")               # a source gone since: named with plot.json
    with pytest.raises(FileNotFoundError, match=r"plot\.json: no baseline trials in"):
        plot_experiment(figures)
    (tmp_path / "gone").rename(tmp_path / "baseline")
    for spec, error in (("baseline", "not AGENT=EXPERIMENT_DIR"), ("oracle=x", "unknown agent 'oracle'"),
                        (f"lm-baseline={tmp_path}", "no lm-baseline trials")):
        with pytest.raises((ValueError, FileNotFoundError), match=error):
            plot_experiment(figures, spec)
    (tmp_path / "baseline" / "trial-1" / "summary.json").unlink()     # an unfinished trial is not overwritten
    with pytest.raises(FileExistsError, match="--resume"):
        run_experiment(tiny(tmp_path), progress=lambda _: None)
    with pytest.raises(ValueError, match="unknown agents"):
        run_experiment(tiny(tmp_path, agents="baseline,dqn"), progress=lambda _: None)


@pytest.mark.slow
def test_learn_args_reach_every_cerlla_trial_and_bad_ones_stop_the_experiment(tmp_path):
    """``--learn-args`` (given after an '=' on the command line) ends each cerlla trial's command;
    an unknown flag, or one the experiment sets itself, is an error before any trial starts."""
    from cerlla.cli import build_parser
    from cerlla.config import config_from_args
    from cerlla.experiments import trial_command
    from cerlla.parser.protocol import LearnConfig

    args = build_parser().parse_args(["experiment", "heldout", "--learn-args=--no-augment --beam 5",
                                      "--out", str(tmp_path)])
    cfg = config_from_args(args._config_cls, args)
    command = trial_command(cfg, "cerlla", 1, tmp_path / "cerlla" / "trial-1")
    assert command[-3:] == ["--no-augment", "--beam", "5"]
    learn = build_parser().parse_args(command)
    trial = config_from_args(learn._config_cls, learn)
    assert isinstance(trial, LearnConfig) and trial.augment is False and trial.beam == 5 and trial.seed == 1
    assert "--beam" not in trial_command(cfg, "baseline", 1, tmp_path)
    for bad, message in (("--frobnicate", "has no --frobnicate"), ("--beam 4 --seed=3", "--seed=3 is set by")):
        with pytest.raises(ValueError, match=message):
            run_experiment(tiny(tmp_path, agents="cerlla", learn_args=bad), progress=lambda _: None)
    assert not (tmp_path / "cerlla").exists()


@pytest.mark.slow
def test_baseline_args_reach_every_baseline_trial_and_the_view_is_the_experiments(tmp_path):
    from cerlla.baseline.train import BaselineConfig
    from cerlla.cli import build_parser
    from cerlla.config import config_from_args
    from cerlla.experiments import trial_command

    cfg = tiny(tmp_path, baseline_args="--lr 1e-3 --epsilon-decay-steps 64")
    for agent in ("baseline", "lm-baseline"):
        parsed = build_parser().parse_args(trial_command(cfg, agent, 0, tmp_path / agent))
        trial = config_from_args(parsed._config_cls, parsed)
        assert isinstance(trial, BaselineConfig) and trial.lr == 1e-3 and trial.epsilon_decay_steps == 64
        assert trial.steps == 256 and trial.channels == 8 and trial.view == "egocentric"
    paper_view = build_parser().parse_args(trial_command(tiny(tmp_path, baseline_view="room"), "baseline", 0, tmp_path))
    assert config_from_args(paper_view._config_cls, paper_view).view == "room"
    assert "--lr" not in trial_command(cfg, "cerlla", 0, tmp_path)
    for bad, message in (("--beam 5", "`cerlla train-baseline` has no --beam"), ("--channels 64", "--channels is set"),
                         ("--view room", "--view is set")):
        with pytest.raises(ValueError, match=message):
            run_experiment(tiny(tmp_path, baseline_args=bad), progress=lambda _: None)
    assert not (tmp_path / "baseline").exists()


def test_seeds_name_the_trials_and_bad_seeds_are_refused_before_any_trial(tmp_path):
    """``--seeds 131,133`` runs those seeds (evaluation seeds written down before the run) in
    ``AGENT/trial-SEED``, each with its own ``--seed``; an entry that is not a seed, or one given
    twice, is an error that names it."""
    from cerlla.experiments import experiment_trials
    from cerlla.trials import trial_seeds

    cfg = tiny(tmp_path, agents="cerlla,baseline", seeds="131, 133")
    trials = experiment_trials(cfg, ["cerlla", "baseline"], tmp_path)
    assert [(run.relative_to(tmp_path).as_posix(), command[command.index("--seed") + 1])
            for _, run, command in trials] == [("cerlla/trial-131", "131"), ("baseline/trial-131", "131"),
                                               ("cerlla/trial-133", "133"), ("baseline/trial-133", "133")]
    assert trial_seeds(3, None) == [0, 1, 2] and trial_seeds(3, "") == [0, 1, 2]
    for bad, message in (("1,x", "'x' is not a seed"), ("2,-1", "'-1' is not a seed"), ("2,2", "seed 2 is given twice")):
        with pytest.raises(ValueError, match=message):
            run_experiment(tiny(tmp_path, seeds=bad), progress=lambda _: None)
    assert not (tmp_path / "baseline").exists()


@pytest.mark.slow
def test_an_experiment_on_a_task_file_tabulates_its_own_tasks(tmp_path, capsys):
    """Breadth and the task-by-task rows come from the family the trials ran on, not the paper's
    162: sentences of a task file that no paper task has, their goal sets of 1, 2 and 12 objects."""
    family = tmp_path / "mine.jsonl"
    family.write_text("\n".join(json.dumps(t) for t in [
        {"instruction": "grab the crimson sphere", "goals": [["red", "ball"]]},
        {"instruction": "grab a crimson or azure sphere", "goals": [["red", "ball"], ["blue", "ball"]]},
        {"instruction": "grab anything but a sphere", "expression": "~ball"}]) + "\n")
    run_experiment(tiny(tmp_path / "exp", kind="simultaneous", trials=1, jobs=1, family=str(family)),
                   progress=lambda _: None)
    trial = tmp_path / "exp" / "baseline" / "trial-0"
    breadth = success_by_breadth({"baseline": [trial]})["baseline/train"]
    assert set(breadth) == {1, 2, 12} and all(r["tasks"] == 1 for r in breadth.values())
    assert main(["task-success", str(trial), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["task"], r["right_objects"]) for r in rows] == [(0, 1), (1, 2), (2, 12)]
    assert rows[2]["instruction"] == "grab anything but a sphere"


@pytest.mark.slow
def test_cerlla_may_be_evaluated_more_often_than_the_baselines(tmp_path):
    from cerlla.experiments import trial_command

    def every(cfg, agent):
        command = trial_command(cfg, agent, 0, tmp_path / agent)
        return int(command[command.index("--eval-every") + 1])

    cfg = tiny(tmp_path, cerlla_eval_every=32)
    assert (every(cfg, "cerlla"), every(cfg, "baseline"), every(cfg, "lm-baseline")) == (32, 128, 128)
    assert every(tiny(tmp_path), "cerlla") == 128


@pytest.mark.slow
def test_resume_after_a_kill_continues_the_same_trial(tmp_path):
    cmd = [sys.executable, "-m", "cerlla.cli", "experiment", "simultaneous", "--agents", "baseline", "--trials", "1",
           "--baseline-steps", "768", "--eval-every", "256", "--eval-episodes", "1", "--baseline-channels", "8",
           "--jobs", "1", "--out", str(tmp_path)]
    run = tmp_path / "baseline" / "trial-0"
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 300
    while not (run / "train_state.safetensors").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "no checkpoint was written"
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)                             # the experiment and its trial
    proc.wait()
    assert not (run / "summary.json").exists()
    subprocess.run(cmd + ["--resume"], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
    assert "resumed" in (run / "stdout.log").read_text()
    assert json.loads((run / "summary.json").read_text())["env_steps"] == 768


@pytest.mark.slow
def test_the_ablation_runs_each_variant_and_tabulates_them(tmp_path):
    """Two variants of the learning loop on one easy task, each a real `cerlla learn` process;
    the table is rebuilt from their summaries alone."""
    from cerlla.ablation import AblationConfig, ablation_table, run_ablation, variant_flags
    from cerlla.parser.protocol import CERLLA_ADDITIONS

    assert set(variant_flags()) == {"cerlla", "paper", "paper-threshold", "paper-rollouts", "verify-rollouts", "no-search",
                                    "template-search", "ground"} | {"no-" + a.replace("_", "-") for a in CERLLA_ADDITIONS}
    assert variant_flags()["template-search"] == ["--search", "templates"]
    cfg = AblationConfig(variants="cerlla,no-atoms", task_ids="150", steps=3_000, eval_episodes=5,
                         out=str(tmp_path))
    rows = run_ablation(cfg, progress=lambda line: None)
    assert [r["variant"] for r in rows] == ["cerlla", "no-atoms"]
    assert all(r["tasks"] == 1 and r["trials"] == 1 and 0 < r["env_steps"] for r in rows)
    for r in rows:
        assert (r["steps_to_all_solved"] is not None) == (r["solved"] == 1)
    assert ablation_table(tmp_path) == rows
    table = (tmp_path / "ablation.md").read_text()
    assert table.count("\n") == 4 and "| no-atoms | 1 |" in table
    state = json.loads((tmp_path / "no-atoms" / "trial-0" / "state.json").read_text())
    assert state["config"]["atoms"] is False and state["config"]["search"] == "grammar"
    (tmp_path / "no-atoms" / "trial-0" / SUMMARY_FILE).unlink()       # unfinished: only --resume may touch it
    with pytest.raises(FileExistsError):
        run_ablation(cfg)
    one_more = replace(cfg, variants="cerlla", seeds="1")                # a seed added to the table
    assert [r["trials"] for r in run_ablation(one_more, progress=lambda line: None)] == [2]
    seed = json.loads((tmp_path / "cerlla" / "trial-1" / "state.json").read_text())["config"]["seed"]
    assert seed == 1 and not (tmp_path / "cerlla" / "trial-2").exists()


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is a Linux call")
def test_usable_cores_are_those_the_process_may_run_on_not_the_machines():
    """An experiment pinned to one core (as by ``taskset -c 0``) shares one core among its trials."""
    code = ("import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
            "from cerlla.trials import usable_cores; print(usable_cores())")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "1"


@pytest.mark.slow
def test_an_experiment_keeps_the_view_its_baselines_began_with(tmp_path):
    (tmp_path / "experiment.json").write_text(json.dumps({"kind": "heldout", "agents": ["baseline"], "trials": 2,
                                                          "baseline_view": "room"}))
    with pytest.raises(ValueError, match="see the 'room' view: pass --baseline-view room"):
        run_experiment(tiny(tmp_path), progress=lambda _: None)
    assert not (tmp_path / "baseline").exists()


@pytest.mark.slow
def test_an_experiment_recorded_before_the_view_flag_keeps_its_checkpoints_view(tmp_path):
    """An ``experiment.json`` without ``baseline_view`` (written before the flag): the view is the one
    its baseline checkpoints were trained in, and a resume in the other is refused before any trial runs."""
    run_experiment(tiny(tmp_path, trials=1, baseline_view="room"), progress=lambda _: None)
    record = tmp_path / "experiment.json"
    record.write_text(json.dumps({k: v for k, v in json.loads(record.read_text()).items() if k != "baseline_view"}))
    log = tmp_path / "baseline" / "trial-0" / "log.csv"
    before = log.read_text()
    with pytest.raises(ValueError, match="see the 'room' view: pass --baseline-view room"):
        run_experiment(tiny(tmp_path, trials=1, resume=True), progress=lambda _: None)
    assert log.read_text() == before and "baseline_view" not in json.loads(record.read_text())
    assert run_experiment(tiny(tmp_path, trials=1, resume=True, baseline_view="room"),
                          progress=lambda _: None)["baseline/train"]["trials"] == 1


@pytest.mark.slow
def test_a_failed_trial_stops_the_others_and_a_second_experiment_on_the_same_out_is_refused(tmp_path):
    """One trial fails at once (a flag out of bounds); its sibling, a pretraining of a million
    steps, is stopped instead of left running; neither is marked finished."""
    from cerlla.io import claim_run_dir
    from cerlla.trials import run_trials

    long, bad = tmp_path / "long", tmp_path / "bad"
    trials = [("long", long, ["pretrain", "--steps", "1000000", "--num-envs", "4", "--out", str(long)]),
              ("bad", bad, ["pretrain", "--steps", "0", "--out", str(bad)])]
    started = time.monotonic()
    with pytest.raises(RuntimeError, match=r"bad failed \(exit 2\)"):
        run_trials(trials, jobs=2, resume=False, progress=lambda line: None)
    assert time.monotonic() - started < 120                     # not the million steps
    assert not (long / SUMMARY_FILE).exists() and not (bad / SUMMARY_FILE).exists()
    held = claim_run_dir(tmp_path)                              # as a running experiment holds its --out
    try:
        with pytest.raises(ValueError, match="is in use by process"):
            run_experiment(ExperimentConfig(agents="baseline", trials=1, out=str(tmp_path), resume=True))
    finally:
        held.close()


def test_a_results_folder_copy_of_cerlla_trials_is_drawn_with_its_pretraining_steps_given(tmp_path, capsys):
    """A CERLLA trial kept as its log and summary only (a results folder's copy, no state.json):
    the plot says which flag gives its WVFs' pretraining steps, draws its curve from there when
    given, and keeps that in plot.json for the next plot of the folder."""
    for seed, last in ((0, 0.97), (1, 0.99)):
        trial = tmp_path / "cerlla" / f"trial-{seed}"
        trial.mkdir(parents=True)
        (trial / "log.csv").write_text("env_steps,learning_episodes,solved,eval_mean,oracle_mean,held_out_eval_mean,"
                                       f"held_out_oracle_mean,wall_s\n0,0,0,0.0,0.99,,,0.0\n10000,50,162,{last},0.99,,,60.0\n")
        (trial / SUMMARY_FILE).write_text(json.dumps({"env_steps": 10000, "solved": 162, "eval_mean": last}))
    with pytest.raises(FileNotFoundError, match=r"trial-0 holds no state\.json .*--pretrain-steps N"):
        plot_experiment(tmp_path)
    assert main(["plot", str(tmp_path)]) == 2 and "--pretrain-steps" in capsys.readouterr().err
    result = plot_experiment(tmp_path, pretrain_steps=25_024)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["cerlla/train"]["steps"] == [25_024, 35_024] and summary["cerlla/train"]["mean"][-1] == pytest.approx(0.98)
    assert json.loads((tmp_path / "plot.json").read_text()) == {"pretrain_steps": 25_024}   # no other sources
    assert plot_experiment(tmp_path) == result and (tmp_path / "success.png").stat().st_size > 0
