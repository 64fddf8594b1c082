# A SLURM cluster through hydra-submitit-launcher (pip install -e ".[cluster]"):
#   python -m cocktail.main -m hydra/launcher=cocktail_slurm system=oscillator,threed,cartpole seed=0,1,2 \
#       hydra.launcher.partition=<your partition>
# One job per (system, seed); each needs ~2 CPUs and < 4 GB, and finishes within 15 minutes at the default budget.
defaults:
  - submitit_slurm

timeout_min: 60
cpus_per_task: 2
mem_gb: 4
nodes: 1
tasks_per_node: 1
partition: null
array_parallelism: 32
setup:
  - export OMP_NUM_THREADS=1
