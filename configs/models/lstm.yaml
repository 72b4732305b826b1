# nn.LSTM on the ground motion alone (paper baseline): default keyword arguments of mcgru.models.build_model("lstm", ...).
# The paper does not state sizes; these are ours (the tuner searches them).
hidden_size: 64
num_layers: 2
dropout: 0.0
