# Instant-NGP-style multiresolution hash grid (moenerf/fields/hash_grid.py).  `kwargs` are
# the constructor arguments of the smallest expert (the scene box is added by the pipeline);
# expert i gets capacity_factors[i] x its parameters through HashGridField.scale_capacity:
# log2_table_size += round(log2 factor), finest_resolution *= factor^(1/3); null: 2^i.
family: hash
kwargs:
  levels: 16
  features_per_level: 2
  log2_table_size: 16         # 2^16 entries per hashed level for the smallest expert (~1.5M parameters)
  base_resolution: 16
  finest_resolution: 256
  geo_features: 15
  density_hidden: 64
  color_hidden: 64
  color_layers: 2
  sh_degree: 4
  density_activation: trunc_exp
capacity_factors: null
