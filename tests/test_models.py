"""Networks: MC-GRU against a literal step-by-step eq. 2-6, the registry, the shared interface."""

from __future__ import annotations

import math

import pytest
import torch
import yaml

from mcgru.models import MCGRU, MODELS, build_model, model_kwargs
from mcgru.models.mcgru import _MCGRUScan
from mcgru.models.reference import reference_forward
from mcgru.platform import resources


@pytest.mark.parametrize("num_layers, structure_gates", [(1, False), (3, False), (2, True)])
def test_mcgru_equals_naive_eq_2_to_6_outputs_and_gradients(num_layers, structure_gates):
    torch.manual_seed(0)
    net = MCGRU(hidden_size=5, num_layers=num_layers, input_size=2, output_size=3,
                structure_gates=structure_gates).double()
    ground_motion = torch.randn(4, 11, 2, dtype=torch.float64, requires_grad=True)
    structure = torch.randn(4, 2, dtype=torch.float64, requires_grad=True)
    fast, reference = net(ground_motion, structure), reference_forward(net, ground_motion, structure)
    assert fast.shape == (4, 11, 3)
    torch.testing.assert_close(fast, reference, rtol=0, atol=1e-10)
    weights = torch.randn_like(fast)  # a loss that weighs every output differently
    wrt = [ground_motion, structure, *net.parameters()]
    grads_fast = torch.autograd.grad((fast * weights).sum(), wrt)
    grads_reference = torch.autograd.grad((reference * weights).sum(), wrt)
    names = ["ground_motion", "structure", *(n for n, _ in net.named_parameters())]
    for name, a, b in zip(names, grads_fast, grads_reference):
        assert b.abs().max() > 0, name  # every input and parameter really matters
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10, msg=name)


def test_scan_backward_passes_gradcheck():
    torch.manual_seed(1)
    steps, batch, hidden = 5, 3, 4
    gates_x = torch.randn(steps, batch, 3 * hidden, dtype=torch.float64, requires_grad=True)
    w_hrz = torch.randn(2 * hidden, hidden, dtype=torch.float64, requires_grad=True)
    w_hh = torch.randn(hidden, hidden, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_MCGRUScan.apply, (gates_x, w_hrz, w_hh, True))


def test_mcgru_structure_enters_only_the_candidate():
    """With W_xh = W_hh = b_h = 0 and b_s = 0, S alone drives h̃ = tanh(S): a one-step check."""
    net = MCGRU(hidden_size=3, num_layers=1).double()
    layer = net.layers[0]
    with torch.no_grad():
        layer.weight_x.zero_()
        layer.bias_x.zero_()  # r = z = σ(0) = 1/2 at h_0 = 0
        layer.bias_s.zero_()
        layer.weight_s.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    structure = torch.tensor([[0.2, -0.5]], dtype=torch.float64)  # (mass, stiffness)
    hidden = layer(torch.zeros(1, 1, 1, dtype=torch.float64), structure)  # [T=1, B=1, H]
    expected = 0.5 * torch.tanh(torch.tensor([0.2, -0.5, -0.3], dtype=torch.float64))
    torch.testing.assert_close(hidden[0, 0], expected, rtol=0, atol=1e-12)


def test_structure_gates_let_the_structure_set_the_update_gate():
    """The option: S = [S_r; S_z; S_h] and, at h_0 = 0 with no input, h_1 = σ(S_z) ⊙ tanh(S_h)."""
    net = MCGRU(hidden_size=2, num_layers=1, structure_gates=True).double()
    layer = net.layers[0]
    assert layer.weight_s.shape == (6, 2) and layer.bias_s.shape == (6,)
    with torch.no_grad():
        layer.weight_x.zero_()
        layer.bias_x.zero_()
        layer.bias_s.zero_()
        layer.weight_s.copy_(torch.tensor([[0, 0], [0, 0], [3.0, 0], [0, -2.0], [1.0, 0], [0, 1.0]]))
    structure = torch.tensor([[0.5, 0.25]], dtype=torch.float64)  # (mass, stiffness)
    hidden = layer(torch.zeros(1, 1, 1, dtype=torch.float64), structure)
    z = torch.sigmoid(torch.tensor([1.5, -0.5], dtype=torch.float64))
    torch.testing.assert_close(hidden[0, 0], z * torch.tanh(torch.tensor([0.5, 0.25], dtype=torch.float64)),
                               rtol=0, atol=1e-12)


def test_mcgru_initialised_like_nn_gru():
    hidden = 16
    net = MCGRU(hidden_size=hidden, num_layers=2)
    bound = 1 / math.sqrt(hidden)
    for name, parameter in net.layers.named_parameters():
        assert parameter.abs().max() <= bound, name
        assert parameter.abs().max() > 0.5 * bound, name  # uniform over the range, not zeros


@pytest.mark.parametrize("name", list(MODELS))
def test_every_model_shapes_gradients_and_structure_use(name):
    torch.manual_seed(2)
    net = build_model(name, hidden_size=8, num_layers=2)
    ground_motion = torch.randn(3, 20, 1)
    structure = torch.randn(3, 2)
    out = net(ground_motion, structure)
    assert out.shape == (3, 20, 1)
    out.square().mean().backward()
    for parameter_name, parameter in net.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), parameter_name
    other = net(ground_motion, structure.flip(0))  # same records, structures swapped
    uses_structure = name == "mcgru" or name.endswith("_static")
    assert (not torch.allclose(out, other)) == uses_structure


@pytest.mark.parametrize("name", list(MODELS))
def test_sizes_change_the_network(name):
    def count(**kwargs):
        return sum(p.numel() for p in build_model(name, **kwargs).parameters())

    assert count(hidden_size=8, num_layers=1) < count(hidden_size=16, num_layers=1)
    assert count(hidden_size=8, num_layers=1) < count(hidden_size=8, num_layers=2)


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("argument, value", [("hidden_size", 0), ("num_layers", 0),
                                             ("hidden_size", 2.5), ("dropout", 1.0)])
def test_impossible_sizes_raise_naming_the_argument(name, argument, value):
    with pytest.raises(ValueError, match=argument):
        build_model(name, **{argument: value})


def test_registry_errors_list_valid_choices():
    with pytest.raises(ValueError, match="valid: mcgru, gru, lstm, gru_static, lstm_static"):
        build_model("transformer")
    with pytest.raises(ValueError, match="hidden_units.*valid: hidden_size, num_layers, dropout"):
        build_model("mcgru", hidden_units=8)


@pytest.mark.parametrize("name", list(MODELS))
def test_every_model_has_a_default_config_that_builds(name):
    defaults = yaml.safe_load((resources.config_path("models", f"{name}.yaml")).read_text())
    assert set(defaults) <= set(model_kwargs(name))
    assert {"hidden_size", "num_layers", "dropout"} <= set(defaults)
    net = build_model(name, **defaults)
    assert net(torch.zeros(1, 4, 1), torch.zeros(1, 2)).shape == (1, 4, 1)


def test_mcgru_dropout_acts_between_layers_in_training_only():
    torch.manual_seed(3)
    net = MCGRU(hidden_size=8, num_layers=2, dropout=0.5)
    x, s = torch.randn(2, 10, 1), torch.randn(2, 2)
    assert not torch.allclose(net(x, s), net(x, s))
    net.eval()
    torch.testing.assert_close(net(x, s), net(x, s))
    single = MCGRU(hidden_size=8, num_layers=1, dropout=0.5)  # nothing between layers
    torch.testing.assert_close(single(x, s), single(x, s))


def test_mcgru_without_gradients_gives_the_same_outputs():
    """Inference keeps only the hidden states (gates overwritten per step): same numbers."""
    torch.manual_seed(4)
    net = MCGRU(hidden_size=6, num_layers=2).double()
    x, s = torch.randn(3, 15, 1, dtype=torch.float64), torch.randn(3, 2, dtype=torch.float64)
    with_graph = net(x, s)
    with torch.no_grad():
        without = net(x, s)
    torch.testing.assert_close(without, with_graph.detach(), rtol=0, atol=0)
    gates_x, w_hrz, w_hh = torch.randn(7, 2, 12), torch.randn(8, 4), torch.randn(4, 4)
    torch.testing.assert_close(_MCGRUScan.apply(gates_x, w_hrz, w_hh, False),
                               _MCGRUScan.apply(gates_x, w_hrz, w_hh, True), rtol=0, atol=0)


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("ground_motion_shape, structure_shape, wrong", [
    ((2, 10), (2, 2), "ground_motion"),  # no feature axis
    ((2, 10, 3), (2, 2), "ground_motion"),  # wrong input size
    ((2, 0, 1), (2, 2), "ground_motion"),  # no time step
    ((2, 10, 1), (3, 2), "structure"),  # batch mismatch
    ((2, 10, 1), (2,), "structure"),
])
def test_wrong_input_shapes_raise_naming_the_tensor(name, ground_motion_shape, structure_shape, wrong):
    net = build_model(name, hidden_size=4, num_layers=1)
    with pytest.raises(ValueError, match=wrong):
        net(torch.zeros(ground_motion_shape), torch.zeros(structure_shape))


@pytest.mark.parametrize("name", list(MODELS))
def test_every_model_trains_under_bf16_autocast(name):
    """`trainer.precision: bf16-mixed` runs the network under autocast."""
    net = build_model(name, hidden_size=8, num_layers=2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(torch.randn(2, 6, 1), torch.randn(2, 2))
    out.float().square().mean().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in net.parameters())
