# moenerf.train.TrainConfig fields for each training stage; null keeps the core's default.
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
