# @package expert.paper_a
# The paper's first expert: a mediocre DDPG actor (Table I). Training keeps the snapshot whose validation S_r is
# nearest the system's paper_experts[0] (docs/experts.md: the recipe).
kind: mlp
path: ${cocktail.zoo:}/${system.name}/paper_a.pt
train:
  hidden: [64, 64]
  activation: relu
  seed: 11
  total_frames: 204800
  reward: {state_weight: 1.0, control_weight: 0.1}
  snapshot: {safe_rate: "${system.paper_experts[0]}"}
