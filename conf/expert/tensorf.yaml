# TensoRF VM decomposition (moenerf/fields/tensorf.py).  `kwargs` are the constructor
# arguments of the smallest expert (the scene box is added by the pipeline); expert i gets
# capacity_factors[i] x its parameters through TensoRFField.scale_capacity, which solves for
# the voxel budget (a VM's parameters grow as num_voxels^(2/3)); null: 2^i.
# TensoRF's recipe otherwise: 16 density / 48 appearance components per plane, app_dim 27,
# the MLP_Fea decoder (feature PE 2, view PE 2, 128 hidden), factor lr 0.02, MLP lr 1e-3,
# init scale 0.1, log-spaced upsampling from num_voxels_init.
family: tensorf
kwargs:
  num_voxels: 512000          # 80^3 final budget: ~1.3M parameters, about the dense smallest expert's
  num_voxels_init: 32768      # 32^3 at the start
  upsample_steps: [200, 400, 600, 800]
  density_components: 16
  app_components: 48
  app_dim: 27
  mlp_hidden: 128
  alpha_init: 0.01
  l1_weight: 0.0
capacity_factors: null
