# @package expert.td3
# The SB3 expert `python -m my_envs.train_expert` trains (a path relative to where you run, or absolute).
kind: sb3
path: experts/td3.zip
