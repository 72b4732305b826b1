# Case 4 (OpenSees RC frame): overrides of the schema's defaults (mcgru.config), the column's
# recipe (configs/train/column.yaml) as the starting point: whole records (residual drifts and
# the late free vibration), sign flip (exact for every case), features log-scaled as the frame
# declares them, a cosine schedule, gradient clipping. Not tuned on this case yet (docs/frame.md).
data:
  batch_size: 32
  sign_flip: true
optim:
  lr: 3.0e-3
  scheduler: cosine
trainer:
  gradient_clip_val: 1.0
  max_epochs: 120
  patience: 40
  max_time: "00:01:15:00"
presets:
  quick:
    trainer:
      max_epochs: 75
      patience: 40
      max_time: "00:00:25:00"
    fixed_structure:
      trainer:
        max_epochs: 800
        patience: 200
        max_time: "00:00:14:00"
  paper:
    fixed_structure:
      trainer:
        max_epochs: 1000
        patience: 300
        max_time: "00:02:00:00"
