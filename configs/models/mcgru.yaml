# MC-GRU (eq. 2-6): default keyword arguments of mcgru.models.build_model("mcgru", ...).
# The paper does not state sizes; these are ours (the tuner searches them).
hidden_size: 64
num_layers: 2
dropout: 0.0
structure_gates: false    # true: the structure enters the reset and update gates too (not the paper's eq. 2-3)
