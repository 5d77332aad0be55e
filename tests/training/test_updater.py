"""The update step's optimizer: fused AdamW where torch has it, the same updates as the per-tensor loop."""

import pytest
import torch

from crl.training.updater import adamw, parameter_groups


def test_fused_adamw_takes_the_loops_steps():
    torch.manual_seed(0)
    models = [torch.nn.Sequential(torch.nn.Linear(16, 32), torch.nn.LayerNorm(32), torch.nn.Linear(32, 4)) for _ in range(2)]
    models[1].load_state_dict(models[0].state_dict())
    optimizers = []
    for model, fused in zip(models, (True, False)):
        optimizer = adamw(parameter_groups(model, lr=1e-2, weight_decay=0.01), lr=1e-2, weight_decay=0.01, fused=fused)
        assert bool(optimizer.param_groups[0].get("fused")) is fused and bool(optimizer.defaults.get("fused")) is fused
        optimizers.append(optimizer)
    x, y = torch.randn(64, 16), torch.randn(64, 4)
    for _ in range(20):
        for model, optimizer in zip(models, optimizers):
            optimizer.zero_grad()
            torch.nn.functional.mse_loss(model(x), y).backward()
            optimizer.step()
    for a, b in zip(models[0].parameters(), models[1].parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_parameters_the_fused_kernel_refuses_take_the_loop_with_a_warning():
    groups = [{"params": [torch.nn.Parameter(torch.zeros(3, dtype=torch.complex64))]}]
    with pytest.warns(UserWarning, match="complex64 on cpu.*per-tensor AdamW"):
        optimizer = adamw(groups, lr=1e-3, weight_decay=0.0)
    assert not optimizer.param_groups[0].get("fused") and not optimizer.defaults.get("fused")
    groups[0]["params"][0].grad = torch.ones(3, dtype=torch.complex64)
    optimizer.step()  # the fused kernel would refuse here, at the first step
