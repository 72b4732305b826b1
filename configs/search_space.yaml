# Optuna search space for `mcgru tune` (see tuning/README.md).
#
# `parameters` map a training-config key (the same dotted keys `mcgru train --set` takes) to an
# Optuna distribution:
#   {type: int, low, high, log: false, step: 1}      -> IntDistribution
#   {type: float, low, high, log: false, step: null} -> FloatDistribution
#   {type: categorical, choices: [...]}               -> CategoricalDistribution
# `defaults` holds the study settings and the parameters every model shares; each entry of
# `models` is merged over it (a model's `parameters` add to or replace the shared ones), and the
# case's entry of `cases` over that (its ladder, its epoch cost, parameters of its own).
#
# `rungs`: successive halving with epochs as the resource. Each rung trains `configs`
# configurations from scratch for `epochs` epochs: the case's own recipe with trainer.max_epochs
# set to them, so its cosine is compressed to the rung (what `mcgru train --max-epochs N` trains);
# the best of a rung by validation loss go on to the next. The last rung gives `configs` only: it
# is the target preset's own schedule. The default (the config's own values, trial 0) is one of
# the configurations of every rung. `mcgru tune --rungs 8x5 4x15 3` replaces the ladder.
# `epoch_s`: s per epoch of the case's recipe at the paper preset on 2 CPU cores (2 DDP processes),
# measured with `make train`; the plan `mcgru tune` prints estimates the study's time from it.

defaults:
  objective:
    metric: val/loss        # a metric key that train() returns (its best value over epochs)
    direction: minimize     # minimize | maximize
  sampler:                  # TPE; each worker process gets its own seed derived from this one
    seed: 42
    n_startup_trials: 5     # random trials before TPE models the history
  rungs:
    - {configs: 12, epochs: 6}
    - {configs: 6, epochs: 18}
    - {configs: 3}
  # Sizes a CPU can afford at the paper's scale: a recurrent step costs ~H² per layer, so hidden
  # 128 x 3 layers is ~6x the default 64 x 2. A new study's first trial is the config's own values
  # (the recipe to beat); they must lie in this space.
  parameters:
    model.hidden_size: {type: int, low: 32, high: 128, log: true}
    model.num_layers: {type: int, low: 1, high: 3}
    optim.lr: {type: float, low: 1.0e-3, high: 1.0e-2, log: true}
    data.batch_size: {type: categorical, choices: [16, 32, 64]}

models:
  mcgru: {}
  gru: {}
  lstm: {}
  gru_static: {}
  lstm_static: {}

# Each case's ladder, sized so that `make tune CASE=<case>` (paper preset, 1 worker, trials on both
# cores) trains the default and 2 other configurations to the full paper schedule; costs in
# tuning/README.md ("What a study costs").
cases:
  # 120 epochs ~28 min: 8 x 3 + 4 x 10 + 3 x 120 = 424 epochs ~ 99 min + ~15 trainings' start
  # and test (~40 s each), within 2 h. No configuration costs more per epoch than the default
  # (64 x 2, batch 32), so that the 3 finalists fit: hidden <= 64, layers <= 2, batch >= 32.
  column:
    epoch_s: 14
    rungs:
      - {configs: 8, epochs: 3}
      - {configs: 4, epochs: 10}
      - {configs: 3}
    parameters:
      model.hidden_size: {type: int, low: 32, high: 64, log: true}
      model.num_layers: {type: int, low: 1, high: 2}
      data.batch_size: {type: categorical, choices: [32, 64]}
  # 120 epochs ~11 min: 12 x 8 + 6 x 24 + 3 x 120 = 600 epochs ~ 55 min (same cost cap as the column)
  frame:
    epoch_s: 5.5
    rungs:
      - {configs: 12, epochs: 8}
      - {configs: 6, epochs: 24}
      - {configs: 3}
    parameters:
      model.hidden_size: {type: int, low: 32, high: 64, log: true}
      model.num_layers: {type: int, low: 1, high: 2}
      data.batch_size: {type: categorical, choices: [32, 64]}
  # at most 1000 epochs with early stopping (patience 45 epochs): the target rung's cost is an upper bound
  bouc_wen:
    epoch_s: 6
    rungs:
      - {configs: 12, epochs: 15}
      - {configs: 6, epochs: 45}
      - {configs: 3}
  # 60 epochs, validation every 3
  linear:
    epoch_s: 4
    rungs:
      - {configs: 16, epochs: 6}
      - {configs: 8, epochs: 18}
      - {configs: 4}
