# @package _global_
# The dense pipelines of the claims benchmark's full size (`python -m pipelines.claims`, conf/claims/full.yaml):
# conf/experiment/claims_base.yaml with the quick preset's experts (48^3 -> 61^3 -> 76^3, decoders
# 40 -> 50 -> 63 wide).
defaults:
  - claims_base
expert:
  kwargs:
    num_voxels: 110592        # 48^3 for the smallest expert
    mlp_hidden: 40
    upsample_steps: []
