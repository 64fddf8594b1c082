# @package _global_
# The default budget: the values in cocktail/config.py. See docs/results.md for what it gives and how long it takes.
