# Optuna search space for `mcgru tune` (see tuning/README.md).
#
# `parameters` map a training-config key (the same dotted keys `mcgru train --set` takes) to an
# Optuna distribution:
#   {type: int, low, high, log: false, step: 1}      -> IntDistribution
#   {type: float, low, high, log: false, step: null} -> FloatDistribution
#   {type: categorical, choices: [...]}               -> CategoricalDistribution
# `defaults` holds the study settings and the parameters every model shares; each entry of
# `models` is merged over it (a model's `parameters` add to or replace the shared ones).

defaults:
  objective:
    metric: val/loss        # a metric key that train() returns (its best value over epochs)
    direction: minimize     # minimize | maximize
  sampler:                  # TPE; each worker process gets its own seed derived from this one
    seed: 42
    n_startup_trials: 5     # random trials before TPE models the history
  pruner:                   # median | hyperband | none, fed once per epoch with `metric`
    name: median
    n_startup_trials: 4     # trials that complete before anything is pruned
    n_warmup_steps: 10      # epochs of a trial that are never pruned (early val losses are noisy)
  # Sizes a CPU study can afford and a paper-scale training can use: a recurrent step costs
  # ~H² per layer, so hidden 128 x 3 layers is ~6x the default 64 x 2 (a trial of the column's
  # quick preset ~20 min, its paper-scale training ~3 h on 2 cores). A new study's first trial
  # is the config's own values (the recipe to beat) when they lie in this space.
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
