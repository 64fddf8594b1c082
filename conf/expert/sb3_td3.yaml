# @package expert.sb3_td3
# A Stable-Baselines3 TD3 actor trained on the Gymnasium env itself (benchmarks/train_sb3_expert.py: the recipe);
# any SB3 .zip of your own works the same way: expert=[sb3_td3,lqr] expert.sb3_td3.path=...
kind: sb3
path: ${cocktail.zoo:}/${system.name}/sb3_td3.zip
