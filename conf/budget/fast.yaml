# @package _global_
# Half of every trainer's length (cocktail.config.TRAINING_LENGTHS): what it saves and what it costs kappa* are
# measured in docs/benchmarks.md, "A fast budget".
train_scale: 0.5
