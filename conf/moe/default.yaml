# The mixture (moenerf/moe): one finetune per k in top_k, plus the ensemble (k=M, G_i=1/M).
# null options keep moenerf.config.MoEConfig's defaults (the paper's formulation).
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
# point, position only, straight-through weights for Top-1.  The paper's gate: layers=2 hidden=64;
# the authors': layers=1 hidden=64 use_dirs=true.  Any key is a plain override (moe.gate.noise=0.5).
gate: {}
# moenerf/moe/density_filter.py: V_D's source expert (init), alpha threshold, learned,
# resolution, and whose voxel the sampling step is counted in (step).
filter: {}
