# A SLURM cluster through hydra-submitit-launcher:
#   python -m pipelines.run -m hydra/launcher=slurm hydra.launcher.partition=cpu moe.lambda_aux=1e-4,1e-3,1e-2
# Needs a file system shared by the submitting host and the nodes: `workdir` (stage cache,
# checkpoints) and the tracking store must be reachable from every node -- point
# tracking.uri (or MLFLOW_TRACKING_URI) at an MLflow server rather than a SQLite file.
# Jobs inherit MOENERF_SWEEP_RUN_ID from the submitting shell (sbatch exports the
# environment), which nests them under the sweep's MLflow run.
defaults:
  - submitit_slurm

timeout_min: 720
cpus_per_task: 8
tasks_per_node: 1
nodes: 1
mem_gb: 32
gpus_per_node: null
array_parallelism: 16
max_num_timeout: 3            # requeue after a time-out: stages resume from their checkpoints
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
setup: []
