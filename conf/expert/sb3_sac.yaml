# @package expert.sb3_sac
# A Stable-Baselines3 SAC actor trained on the Gymnasium env itself (benchmarks/train_sb3_expert.py: the recipe);
# any SB3 .zip of your own works the same way: expert=[sb3_sac,lqr] expert.sb3_sac.path=...
kind: sb3
path: ${cocktail.zoo:}/${system.name}/sb3_sac.zip
