# @package expert.paper_b
# The paper's second expert: another mediocre DDPG actor (tanh instead of ReLU, another seed), kept at the snapshot
# nearest the system's paper_experts[1] that fails on the fewest validation states paper_a also fails on
# (complementary experts, as the paper assumes; docs/experts.md).
kind: mlp
path: ${cocktail.zoo:}/${system.name}/paper_b.pt
train:
  hidden: [64, 64]
  activation: tanh
  seed: 12
  total_frames: 204800
  reward: {state_weight: 1.0, control_weight: 0.1}
  snapshot: {safe_rate: "${system.paper_experts[1]}", complement: paper_a}
