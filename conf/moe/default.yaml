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
gate: {}
filter: {}
