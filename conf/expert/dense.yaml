# DVGO-style dense grid (moenerf/fields/dense_grid.py).  `kwargs` are the constructor
# arguments of the smallest expert (the scene box is added by the pipeline); expert i
# gets capacity_factors[i] x its parameters through DenseGridField.scale_capacity
# (null: 2^i, each expert about twice the previous one).
family: dense
kwargs:
  num_voxels: 110592          # 48^3 for the smallest expert
  feature_channels: 12
  mlp_hidden: 64
  mlp_layers: 2
  view_freqs: 4
  upsample_steps: []
capacity_factors: null
