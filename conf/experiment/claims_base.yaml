# @package _global_
# What the pipelines of the claims benchmark's full size share, whatever the expert family
# (conf/experiment/claims.yaml, claims_tensorf.yaml, claims_hash.yaml): the quick preset at 40% of its
# steps on 64x64 views, Top-2 against the paper's baseline (the restart and equal-time controls
# are the main job's, docs/moe.md: restart ties the baseline there), so the ~40 pipelines of the
# full set fit about two hours.
defaults:
  - override /scene: diffuse
jobs: 2
controls: [baseline]
data:
  resolution: 64
  num_train: 60
  num_val: 10                 # what selects: the best control, lambda (C8), the best gate resolution (C6)
  num_test: 25                # what is reported, with the CI over views
moe:
  num_experts: 3
  top_k: [2]
  ensemble: false
  lambda_aux: 1.0e-3
train:
  pretrain: {steps: 600, batch_rays: 1024, checkpoint_every: 200, log_every: 50, occupancy_every: 100, occupancy_start: 50}
  finetune: {steps: 300, batch_rays: 1024, checkpoint_every: 100, log_every: 50, occupancy_every: 100, occupancy_start: 0}
eval:
  experts: true
  max_images: 0
