# @package _global_
# For tests: a 16x16 scene of a few views, tiny grids, tens of steps -- seconds per pipeline.
defaults:
  - override /scene: diffuse
threads: 1                    # tests share two cores
data:
  resolution: 16
  num_train: 4
  num_val: 2
  num_test: 2
  supersample: 1
expert:
  kwargs:
    num_voxels: 4096          # 16^3 smallest expert
    mlp_hidden: 16
    upsample_steps: []
moe:
  num_experts: 2
  top_k: [1]
  gate:
    resolution: 8
    hidden: 16
train:
  pretrain:
    steps: 20
    batch_rays: 128
    checkpoint_every: 10
    log_every: 5
    occupancy_every: 0
  finetune:
    steps: 10
    batch_rays: 128
    checkpoint_every: 5
    log_every: 5
    occupancy_every: 0
eval:
  experts: true
  max_images: 1
  write_renders: true
  occupancy_resolution: 16
