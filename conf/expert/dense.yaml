# DVGO-style dense grid (moenerf/fields/dense_grid.py).  `kwargs` are the constructor
# arguments of the smallest expert (the scene box is added by the pipeline); expert i
# gets capacity_factors[i] x its parameters through DenseGridField.scale_capacity
# (null: 2^i, each expert about twice the previous one).
# decoder_scaling: resolution -- the colour MLP's width grows with the voxels per axis
# (40 -> 50 -> 63 for M=3), so a low-resolution expert is cheaper per point than a high one:
# with equal widths every kept point costs a whole expert plus the gate and Top-1 cannot cost
# less than the highest expert alone (docs/moe.md, "Efficiency").  decoder_scaling: fixed
# gives every expert mlp_hidden.
family: dense
kwargs:
  num_voxels: 110592          # 48^3 for the smallest expert
  feature_channels: 12
  mlp_hidden: 40              # the smallest expert's; the highest of M=3 is 63 wide
  mlp_layers: 2
  view_freqs: 4
  upsample_steps: []
  decoder_scaling: resolution
capacity_factors: null
