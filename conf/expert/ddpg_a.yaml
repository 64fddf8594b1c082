# @package expert.ddpg_a
# A DDPG actor: 64x64 ReLU, state-weighted reward, longer training.
kind: mlp
path: ${cocktail.zoo:}/${system.name}/ddpg_a.pt
train:
  hidden: [64, 64]
  activation: relu
  seed: 1
  total_frames: 204800
  reward: {state_weight: 1.0, control_weight: 0.1}
