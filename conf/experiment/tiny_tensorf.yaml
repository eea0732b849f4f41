# @package _global_
# The tiny preset (tests: seconds per pipeline) over TensoRF experts.  The tiny preset's own
# expert sizes are the dense family's constructor arguments, so this one restates the rest.
defaults:
  - override /scene: diffuse
  - override /expert: tensorf
threads: 1
data: {resolution: 16, num_train: 4, num_val: 0, num_test: 2, supersample: 1}
expert:
  kwargs:
    num_voxels: 4096          # 16^3 final budget for the smallest expert
    num_voxels_init: 512
    upsample_steps: [5, 10]
    density_components: 4
    app_components: 8
    app_dim: 8
    mlp_hidden: 16
moe:
  num_experts: 2
  top_k: [1]
  gate: {grid: factorized, resolution: 8}
train:
  pretrain: {steps: 20, batch_rays: 128, checkpoint_every: 10, log_every: 5, occupancy_every: 0}
  finetune: {steps: 10, batch_rays: 128, checkpoint_every: 5, log_every: 5, occupancy_every: 0}
eval: {experts: true, max_images: 1, write_renders: true, occupancy_resolution: 16}
