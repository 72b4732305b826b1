# nn.LSTM with mass and stiffness appended to every step: default keyword arguments of mcgru.models.build_model("lstm_static", ...).
# The paper does not state sizes; these are ours (the tuner searches them).
hidden_size: 64
num_layers: 2
dropout: 0.0
