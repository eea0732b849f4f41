# moenerf.config.EvalConfig fields (null: the core's default), and whether each
# pretrained expert is also evaluated on its own.
experts: true
split: test
max_images: 0
write_renders: true
