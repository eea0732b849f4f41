# The pipeline: pretrain M experts -> finetune gate + MoE for each k (and the ensemble)
# -> evaluate every model and the extended single-expert baseline -> report.
#   python -m pipelines.run                                   (the defaults below)
#   python -m pipelines.run experiment=quick                  (the README main job)
#   python -m pipelines.run scene=glossy moe.num_experts=4 moe.top_k=2 moe.lambda_aux=1e-3
#   python -m pipelines.run scene=folder scene.path=DIR       (a Blender, NSVF or LLFF dataset folder)
#   python -m pipelines.run -m moe.lambda_aux=1e-4,1e-3,1e-2 moe.num_experts=3,4,5 [hydra/launcher=joblib]
# The schema (types, known keys) is pipelines/config/schema.py, derived from moenerf/config.py;
# see pipelines/README.md.
defaults:
  - pipeline_schema
  - scene: diffuse
  - expert: dense
  - moe: default
  - train: default
  - eval: default
  - tracking: local
  - _self_
  - experiment: null
  - override hydra/help: moenerf

# relative paths are taken from the directory the command runs in
workdir: outputs
cache: true
baseline: true
seed: 0
threads: 0
progress: false
name: null

hydra:
  run:
    dir: ${workdir}/runs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: ${workdir}/sweeps/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [workdir, experiment, tracking, tracking.uri, threads, progress]
  callbacks:
    sweep_tracking:
      _target_: pipelines.run.SweepCallback
