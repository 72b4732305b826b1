# Case 2 (Bouc-Wen SDOF): overrides of the schema's defaults (mcgru.config). Hysteresis makes the loss noisier:
# a plateau schedule and gradient clipping keep late epochs stable. The residual drift the
# hysteresis leaves is most of the signal and is learnt late (MC-GRU: after ~30 epochs of the
# paper preset), so the budget is long; the exact augmentations are those of the linear case.
data:
  batch_size: 32
  sign_flip: true
  train_window: 500
optim:
  lr: 3.0e-3
  scheduler: plateau
  plateau_patience: 5         # validations (patience // 3 before it was a key of its own)
trainer:
  gradient_clip_val: 1.0
  max_epochs: 1000
  patience: 15               # validations, i.e. 45 epochs
  check_val_every_n_epoch: 3
