# @package _global_
# conf/experiment/claims_base.yaml with TensoRF experts: the smallest one's final budget 48^3 voxels
# (the dense smallest expert's), grown from 24^3 at 1/6, 1/3 and 1/2 of the pretraining.
defaults:
  - claims_base
  - override /expert: tensorf
expert:
  kwargs:
    num_voxels: 110592
    num_voxels_init: 13824
    upsample_steps: [100, 200, 300]
    mlp_hidden: 64
