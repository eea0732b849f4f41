# The claims benchmark's full size: `python -m pipelines.claims` (size=full is the default).
# Every pipeline is `python -m pipelines.run` with `base` + its family's overrides + the claim's
# own; they share one work folder, so the stage cache trains each expert once for every claim.
# About two hours on 2 CPU cores with the cache cold (docs/claims.md has the measured time).
base: []
families:                     # the overrides that make each family's experts
  dense: [experiment=claims]
  tensorf: [experiment=claims_tensorf]
  hash: [experiment=claims_hash]
scenes: [diffuse, glossy, translucent]
scene: diffuse                # the scene of the single-scene claims (C2-C7)
num_experts: 3                # M of every claim but C2 and C5
ensemble_experts: [3, 4, 5]   # C2: Top-2 against the ensemble for each M
topk_experts: 5               # C5: k = 1..M for this M
gate_resolutions: [16, 32, 64]  # C6, besides the default (0.8 x the lowest expert's voxels per axis)
gate_kinds: [linear, switch]  # C6: the ablation's other gates
lambdas: [0.0, 1.0e-4, 1.0e-3, 1.0e-2]  # C8
