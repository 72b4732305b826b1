# Case 3 (OpenSees RC column): overrides of the schema's defaults (mcgru.config), measured on the
# quick preset (docs/column.md, "Training recipe"). The exact augmentations of the SDOF cases (sign
# flip; 10 s prefixes of the records, a third of the cost per step) for the first epochs, then whole
# records: the late free vibration and residual drift of the columns are only learnt from whole
# records. Structure inputs log-scaled (mass and stiffness span a factor of 9 and 30 across the
# columns). Cosine schedule, gradient clipping (large, residual-laden responses).
data:
  batch_size: 32
  sign_flip: true
  train_window: 500
  train_window_epochs: 250
  structure_scaling: log
optim:
  lr: 3.0e-3
  scheduler: cosine
trainer:
  gradient_clip_val: 1.0
  max_epochs: 400
  patience: 40
# The case's own settings for a preset, over configs/train/presets/<preset>.yaml.
presets:
  quick:
    data:
      train_window_epochs: 100
    trainer:
      max_epochs: 160
      patience: 40
      max_time: "00:00:25:00"
