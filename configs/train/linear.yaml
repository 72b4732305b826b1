# Case 1 (linear SDOF): overrides of the schema's defaults (mcgru.config). The recipe measured to reach test
# R² 0.967 on the paper preset (issue 4's note): exact augmentations (sign flip, 10 s prefixes
# of the records, a third of the cost per step), a cosine schedule, validation every 3 epochs.
data:
  batch_size: 32
  sign_flip: true
  train_window: 500
optim:
  lr: 3.0e-3
  scheduler: cosine
trainer:
  max_epochs: 60
  patience: 10               # validations, i.e. 30 epochs
  check_val_every_n_epoch: 3
