# The mixture (moenerf/moe): one finetune per k in top_k, plus the ensemble (k=M, G_i=1/M).
# null options keep moenerf.moe.MoEConfig's defaults (the paper's formulation); every gate and
# filter key is listed so that a plain override sets it (moe.gate.straight_through=true).
# top_k: one int or a list; a list finetunes one MoE per k inside one job (moe.top_k=[1,2]),
# while `-m moe.top_k=1,2` makes a sweep of two jobs.
num_experts: 3
top_k: [1, 2]
ensemble: true
lambda_aux: 1.0e-3
weights: null
normalizer: null
combine: null
renormalize: null
# moenerf/moe/gate.py (module docstring): by default a dense V_G at 0.8 x the lowest expert's
# resolution, one hidden layer sized to cost <= max_cost_ratio (0.15) x the cheapest expert per
# point, position only.  The paper's gate: layers=2 hidden=64; the authors': layers=1 hidden=64 use_dirs=true.
gate:
  kind: null
  grid: null
  resolution: null
  channels: null
  hidden: null
  layers: null
  max_cost_ratio: null
  use_dirs: null
  init: null
  init_std: null
  pe_freqs: null
  lr_grid: null
  lr_mlp: null
  temperature: null
  noise: null
  straight_through: null
  hash_levels: null
  hash_log2_size: null
  hash_features: null
  hash_base_resolution: null
  hash_max_resolution: null
# moenerf/moe/density_filter.py: V_D's source expert (init), alpha threshold, whether it is
# learned, its resolution, and whose voxel the sampling step is counted in (step).
filter:
  init: null
  threshold: null
  learned: null
  resolution: null
  lr: null
  distill_weight: null
  step: null
