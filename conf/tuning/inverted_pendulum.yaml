# @package _global_
# Hyper-parameters that differ for inverted_pendulum (selected automatically: conf/config.yaml lists `optional tuning: ${system}`).
verifier:
  bernstein:
    max_partitions: 1024   # 4-D, as cartpole: the 4096 default costs more than it gains
