# TensoRF VM decomposition (moenerf/fields/tensorf.py).  `kwargs` are the constructor
# arguments of the smallest expert (the scene box is added by the pipeline); expert i gets
# capacity_factors[i] x its parameters through TensoRFField.scale_capacity, which solves for
# the voxel budget (a VM's parameters grow as num_voxels^(2/3)); null: 2^i.
# TensoRF's recipe otherwise: 16 density / 48 appearance components per plane, app_dim 27,
# the MLP_Fea decoder (feature PE 2, view PE 2), factor lr 0.02, MLP lr 1e-3, init 0.1.
family: tensorf
kwargs:
  num_voxels: 262144          # 64^3 final budget for the smallest expert (~0.87M parameters)
  num_voxels_init: 32768      # 32^3 at the start, grown log-spaced at upsample_steps
  upsample_steps: [200, 400, 600, 800]
  density_components: 16
  app_components: 48
  app_dim: 27
  mlp_hidden: 128
  l1_weight: 0.0
capacity_factors: null
