# @package _global_
# Half the length of every trainer that makes kappa* (cocktail.config.TRAINING_LENGTHS; the direct baseline keeps
# its own): what it saves and what it costs are measured in docs/benchmarks.md, "A fast budget".
train_scale: 0.5
