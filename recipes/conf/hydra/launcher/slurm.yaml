# SLURM through hydra-submitit-launcher: one job per run of the sweep. Runs resume from their
# checkpoints when requeued (SLURM's SIGUSR2, signal_delay_s before the time limit, writes one
# before submitit requeues the job), so long horizons can
# span several allocations. Set partition/account for your cluster, e.g.
#   hydra.launcher.partition=gpu hydra.launcher.account=myproject
defaults:
  - submitit_slurm

timeout_min: 2880
cpus_per_task: 8
gpus_per_node: 1
tasks_per_node: 1
mem_gb: 64
nodes: 1
partition: null
array_parallelism: 256
max_num_timeout: 5
signal_delay_s: 120
