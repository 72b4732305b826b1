# Case 3 (OpenSees RC column): overrides of the schema's defaults (mcgru.config). 3000 training samples of large,
# residual-laden responses: smaller batches, clipping and a plateau schedule.
data:
  batch_size: 32
optim:
  scheduler: plateau
trainer:
  gradient_clip_val: 1.0
  max_epochs: 400
  patience: 40
