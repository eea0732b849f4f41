# @package _global_
# The dense pipelines of the claims benchmark's full size (`python -m pipelines.claims`, conf/claims/full.yaml):
# conf/experiment/claims_base.yaml with the quick preset's experts (48^3 -> 61^3 -> 76^3, decoders
# 40 -> 50 -> 63 wide), grown DVGO-style from 1/8 of their voxels at 1/6, 1/3 and 1/2 of the
# pretraining: at 600 steps a 76^3 grid trained at full size from the start reaches 30.1 dB on the
# diffuse scene at 64x64 and 35.3 dB grown (48^3: 33.5 / 35.2), in 0.74x the CPU time (docs/claims.md)
defaults:
  - claims_base
expert:
  kwargs:
    num_voxels: 110592        # 48^3 for the smallest expert
    mlp_hidden: 40
    upsample_steps: [100, 200, 300]
