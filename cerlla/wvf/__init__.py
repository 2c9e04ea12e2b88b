"""World value functions: the network, DQN pretraining with all-goal targets,
the basis, composition and checkpoints."""
