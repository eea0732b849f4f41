# moenerf.config.TrainConfig fields for each training stage (every field of it is a key here,
# derived by pipelines/config/schema.py); null keeps the core's default.
# The extended baseline trains the highest expert for finetune.steps more steps.
pretrain:
  steps: 2000
  batch_rays: 2048
  checkpoint_every: 500
  log_every: 50
  seed: ${seed}
finetune:
  steps: 1000
  batch_rays: 2048
  checkpoint_every: 500
  log_every: 50
  seed: ${seed}
