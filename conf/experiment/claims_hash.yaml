# @package _global_
# conf/experiment/claims_base.yaml with hash-grid experts: 8 levels of 2 features, 2^14 entries per
# level for the smallest expert (T grows by log2 of each capacity factor), finest level 128.
defaults:
  - claims_base
  - override /expert: hash
expert:
  kwargs:
    levels: 8
    features_per_level: 2
    log2_table_size: 14
    base_resolution: 16
    finest_resolution: 128
    geo_features: 15
    density_hidden: 32
    color_hidden: 32
    color_layers: 2
    sh_degree: 3
