# @package _global_
# The README main job: a built-in scene, M=3 dense experts, Top-1, Top-2, the ensemble and
# the three single-expert controls (baseline, restart, equal-time), sized to finish in about 15 minutes on 2 CPU cores.
defaults:
  - override /scene: diffuse
# two stages at once, one torch thread each: on two shared cores one stage's two threads spend
# much of their time waiting for each other; and every stage's CPU seconds are then at the same
# thread count, which the equal-time control compares
jobs: 2
data:
  resolution: 100
  num_train: 100
  num_val: 20                 # validation views: what selects (the best single model, a sweep's objective)
  num_test: 50                # every test view of the built-in scenes: the CI over views needs them
expert:
  kwargs:
    num_voxels: 110592        # 48^3 -> 61^3 -> 76^3 for M=3 (factors 1, 2, 4)
    mlp_hidden: 40            # decoders 40 -> 50 -> 63 wide (conf/expert/dense.yaml: decoder_scaling)
    upsample_steps: []
moe:
  num_experts: 3
  top_k: [1, 2]
  ensemble: true
  lambda_aux: 1.0e-3
train:
  pretrain:
    steps: 1500
    batch_rays: 1024
    checkpoint_every: 500
    log_every: 50
    occupancy_every: 100
    occupancy_start: 50
  finetune:
    steps: 750
    batch_rays: 1024
    checkpoint_every: 250
    log_every: 50
    occupancy_every: 100
    occupancy_start: 0
eval:
  experts: true
  max_images: 0
