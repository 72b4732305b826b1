"""`torch.nn` recurrent baselines: GRU and LSTM, with or without the structure as a static input.

- `GRUNet`, `LSTMNet` (`gru`, `lstm`): the paper's baselines (Tables 6, 12), driven by the
  ground motion alone; the structure argument is ignored, so they fit one structure.
- `GRUStaticNet`, `LSTMStaticNet` (`gru_static`, `lstm_static`): the same networks with the
  (normalised) mass and stiffness concatenated to every time step, the usual way of feeding
  static covariates (e.g. PyTorch Forecasting) and the fair ablation of MC-GRU's eq. 4-5.

All share MC-GRU's interface: forward(ground_motion [B, T, input_size], structure
[B, structure_size]) -> displacement [B, T, output_size]; a linear head per time step.
"""

from __future__ import annotations

import torch
from torch import nn

from mcgru.models.mcgru import check_inputs, check_network


class RecurrentNet(nn.Module):
    """`rnn_type` (nn.GRU or nn.LSTM) stack + linear head; `static` feeds the structure per step."""

    rnn_type: type[nn.RNNBase]
    static: bool

    def __init__(
        self,
        hidden_size: int = 64,
        num_layers: int = 2,
        dropout: float = 0.0,
        input_size: int = 1,
        structure_size: int = 2,
        output_size: int = 1,
    ):
        super().__init__()
        check_network(hidden_size=hidden_size, num_layers=num_layers, dropout=dropout,
                      input_size=input_size, structure_size=structure_size, output_size=output_size)
        self.rnn = self.rnn_type(
            input_size + (structure_size if self.static else 0),
            hidden_size,
            num_layers,
            batch_first=True,
            dropout=dropout if num_layers > 1 else 0.0,  # torch warns on dropout with one layer
        )
        self.head = nn.Linear(hidden_size, output_size)
        self.input_size, self.structure_size = input_size, structure_size

    def forward(self, ground_motion: torch.Tensor, structure: torch.Tensor) -> torch.Tensor:
        check_inputs(ground_motion, structure, self.input_size, self.structure_size)
        x = ground_motion  # [B, T, input_size]
        if self.static:
            steps = ground_motion.shape[1]
            static = structure.unsqueeze(1).expand(-1, steps, -1)  # [B, T, structure_size]
            x = torch.cat((ground_motion, static), dim=2)
        if x.device.type == "cpu":
            # CPU autocast sends nn.LSTM to oneDNN's bf16 kernel, which CPUs without AVX-512
            # cannot build ("could not create a primitive descriptor"); nn.GRU already runs in
            # float32 there. Both recurrences run in float32 on a CPU, the head under autocast.
            with torch.autocast("cpu", enabled=False):
                hidden, _ = self.rnn(x.float())  # [B, T, H]
        else:
            hidden, _ = self.rnn(x)  # [B, T, H]
        return self.head(hidden)


class GRUNet(RecurrentNet):
    """`gru`: nn.GRU on the ground motion alone (paper baseline)."""

    rnn_type, static = nn.GRU, False


class LSTMNet(RecurrentNet):
    """`lstm`: nn.LSTM on the ground motion alone (paper baseline)."""

    rnn_type, static = nn.LSTM, False


class GRUStaticNet(RecurrentNet):
    """`gru_static`: nn.GRU with mass and stiffness appended to every time step."""

    rnn_type, static = nn.GRU, True


class LSTMStaticNet(RecurrentNet):
    """`lstm_static`: nn.LSTM with mass and stiffness appended to every time step."""

    rnn_type, static = nn.LSTM, True
