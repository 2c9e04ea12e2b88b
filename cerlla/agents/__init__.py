"""Agents: what acts in a room given its frame and an instruction.

Every agent has one interface (:class:`Agent`): ``reset(num_envs)`` when episodes start in
that many rooms, ``act(frames, instructions, envs)`` on a batch of them, ``end(envs)`` when
their episodes end.  CERLLA and the oracle act greedily on the world
value functions composed from an instruction's expression (:class:`ComposedWVFAgent`: the
learned parser's expression, or the ground truth); the baselines on their Q-network
(:class:`BaselineAgent`).  All of them act through the loop guard unless told not to.
"""

from cerlla.agents.agents import (
    Agent,
    BaselineAgent,
    ComposedWVFAgent,
    baseline_agent,
    cerlla_agent,
    oracle_agent,
    run_agent,
)

__all__ = ["Agent", "BaselineAgent", "ComposedWVFAgent", "baseline_agent", "cerlla_agent", "oracle_agent", "run_agent"]
