"""The paper's baselines: BabyAI's network, trained by DQN on every task at once (``train``).

The names of the choices live here, apart from the torch modules: the trainer, the benchmark
and the experiments offer the same ones.
"""

ENCODERS = ("gru", "mpnet")
"""Instruction encoders (:mod:`cerlla.baseline.encoders`): the Baseline's GRU, the LM Baseline's frozen mpnet."""

VIEWS = ("room", "egocentric")
"""What the network is shown (:data:`cerlla.baseline.model.VIEW_CODES`): the room from above, or around the agent."""
