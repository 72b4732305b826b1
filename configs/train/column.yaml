# Case 3 (OpenSees RC column): overrides of the schema's defaults (mcgru.config), measured on the
# quick preset (docs/column.md, "Training recipe"). Whole records: the late free vibration and the
# residual drift of the columns, most of the response of the heavy and slender ones, are only learnt
# from whole records (10 s windows, exact for the SDOF cases, scored R² 0.0-0.2 on test column 2).
# Sign flip (exact for every case); structure inputs log-scaled (mass and stiffness span a factor
# of 6 and 25 across the columns); a cosine schedule; gradient clipping (large, residual-laden
# responses).
data:
  batch_size: 32
  sign_flip: true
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
    trainer:
      max_epochs: 75
      patience: 40
      max_time: "00:00:25:00"
