# Case 2 (Bouc-Wen SDOF): overrides of configs/train.yaml. Hysteresis makes the loss noisier:
# a plateau schedule and gradient clipping keep late epochs stable.
optim:
  scheduler: plateau
  gradient_clip_val: 1.0
trainer:
  max_epochs: 400
  patience: 40
