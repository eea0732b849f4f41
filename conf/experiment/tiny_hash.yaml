# @package _global_
# The tiny preset (tests: seconds per pipeline) over hash-grid experts.  The tiny preset's own
# expert sizes are the dense family's constructor arguments, so this one restates the rest.
defaults:
  - override /scene: diffuse
  - override /expert: hash
threads: 1
data: {resolution: 16, num_train: 4, num_val: 0, num_test: 2, supersample: 1}
expert:
  kwargs:
    levels: 4
    features_per_level: 2
    log2_table_size: 10
    base_resolution: 4
    finest_resolution: 32
    geo_features: 7
    density_hidden: 16
    color_hidden: 16
    color_layers: 1
    sh_degree: 2
moe:
  num_experts: 2
  top_k: [1]
  gate: {grid: hash, resolution: 8, hash_levels: 3, hash_log2_size: 10}
train:
  pretrain: {steps: 20, batch_rays: 128, checkpoint_every: 10, log_every: 5, occupancy_every: 0}
  finetune: {steps: 10, batch_rays: 128, checkpoint_every: 5, log_every: 5, occupancy_every: 0}
eval: {experts: true, max_images: 1, write_renders: true, occupancy_resolution: 16}
