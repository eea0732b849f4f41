# Instant-NGP-style multiresolution hash grid (moenerf/fields/hash_grid.py).  `kwargs` are
# the constructor arguments of the smallest expert (the scene box is added by the pipeline);
# expert i gets capacity_factors[i] x its parameters through HashGridField.scale_capacity:
# log2_table_size += round(log2 factor), finest_resolution (and sampling_resolution, if set)
# *= factor^(1/3); null: 2^i.  8 levels of 4 features rather than iNGP's 16 x 2: the same
# features per point with half the gathers, which is what costs on the CPU.
family: hash
kwargs:
  levels: 8
  features_per_level: 4
  log2_table_size: 16         # 2^16 entries per hashed level: ~1.5M parameters, about the dense smallest expert's
  base_resolution: 16
  finest_resolution: 256
  geo_features: 15
  density_hidden: 64
  color_hidden: 64
  color_layers: 2
  sh_degree: 4
  density_activation: trunc_exp
capacity_factors: null
