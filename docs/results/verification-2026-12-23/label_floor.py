"""The fewest goal labels that verify each task of a task file against every rival of goal
verification's fixed pool (every expression of at most two literals over the nine attributes):
a label is one episode's pick, a goal seen rewarded or not; a rival is ruled out by a goal it
rewards that is seen unrewarded or one it does not reward seen rewarded.  Rooms are ignored (as if
every room held the goal wanted), so this is a floor under the episodes a verdict needs.

    .venv/bin/python docs/results/verification-2026-12-23/label_floor.py runs/extended-words-held-out.json
"""

import itertools
import json
import sys
from collections import Counter

import numpy as np

from cerlla.domain.attributes import ATTRIBUTES, NUM_OBJECTS
from cerlla.domain.expression import evaluate, parse
from cerlla.domain.families import load_tasks
from cerlla.parser.search import grammar_search

SIGNATURES = sorted({evaluate(parse(text)) for text in grammar_search(list(ATTRIBUTES), max_leaves=2)} - {0})


def fewest_labels(goals: int) -> int:
    rivals = [s for s in SIGNATURES if s != goals]
    rules_out = np.array([[(rival >> g & 1) != (goals >> g & 1) for rival in rivals] for g in range(NUM_OBJECTS)])
    for k in range(1, NUM_OBJECTS + 1):
        if any(rules_out[list(chosen)].any(axis=0).all() for chosen in itertools.combinations(range(NUM_OBJECTS), k)):
            return k
    return NUM_OBJECTS


tasks = load_tasks(sys.argv[1])
floor: dict[int, int] = {}
counts = Counter(floor.setdefault(t.goal_mask, fewest_labels(t.goal_mask)) for t in tasks)
print(json.dumps({"tasks": len(tasks), "rival_signatures": len(SIGNATURES),
                  "fewest_labels": dict(sorted(counts.items())),
                  "mean": round(sum(k * n for k, n in counts.items()) / len(tasks), 2)}))
