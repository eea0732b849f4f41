# @package _global_
# The paper's settings (Sec. 4.1): M=5 experts, each ~2x the parameters of the previous,
# lambda = 1e-3, Top-1 and Top-2 and the ensemble, 20k finetune iterations, the full test
# split.  NOT for a laptop: on 2 CPU cores this is days of compute; it is here to document
# the settings and for a machine with a GPU (set expert.kwargs / scene as needed).
defaults:
  - override /scene: diffuse
data:
  resolution: null            # the scene's own (100x100 for the built-ins; 800x800 for Blender data)
  num_train: null
  num_val: null
  num_test: null
expert:
  kwargs:
    num_voxels: 2097152       # 128^3 smallest expert -> 2x per expert up to ~203^3
    mlp_hidden: 128
    upsample_steps: [1000, 2000, 3000, 4000]
moe:
  num_experts: 5
  top_k: [1, 2]
  ensemble: true
  lambda_aux: 1.0e-3
  gate:
    resolution: 128
train:
  pretrain:
    steps: 20000
    batch_rays: 8192
    checkpoint_every: 1000
    occupancy_every: 500
  finetune:
    steps: 20000
    batch_rays: 8192
    checkpoint_every: 1000
    occupancy_every: 500
eval:
  experts: true
  max_images: 0
