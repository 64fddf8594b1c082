# @package expert.ddpg_b
# A second DDPG actor with other hyper-parameters: 32x32 tanh, energy-weighted reward, shorter training.
kind: mlp
path: ${cocktail.zoo:}/${system.name}/ddpg_b.pt
train:
  hidden: [32, 32]
  activation: tanh
  seed: 2
  total_frames: 102400
  reward: {state_weight: 0.5, control_weight: 0.3}
