# @package _global_
# The README main job: a built-in scene, M=3 dense experts, Top-1, Top-2, the ensemble and
# the extended baseline, sized to finish in about 15 minutes on 2 CPU cores.
defaults:
  - override /scene: diffuse
data:
  resolution: 100
  num_train: 100
  num_val: 0
  num_test: 10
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
