"""Tests for hfrl.agents.layers: spectral normalisation (σ, power-iteration schedule, gradient, init gain) and the
big-head gradient buffer."""

import copy
import math

import torch
import torch.nn.functional as F

from hfrl.agents.layers import SNLinear


def test_spectral_norm_overwrites_scale_without_gain():
    """Without the gain the SN head output would not be fan-in-correct (the warning in reference-facts)."""
    torch.manual_seed(0)
    head = SNLinear(1024, 8 * 256, sn=True, init_iters=50, out_std=1 / 16, zero_bias=True)  # actor W2 head
    z = F.layer_norm(torch.randn(64, 1024), (1024,))
    raw = (head(z) - head.bias) / head.gain  # = (W/σ) z
    assert raw.std() > 3 / math.sqrt(256)  # ≥ 3× too large for fan-in 256
    assert abs(head(z).std() * math.sqrt(256) - 1) < 0.25  # gain fixes it


def _sn_with_gap(fan_in, fan_out, seed):
    """SNLinear whose weight has a clear spectral gap (σ1 = 3, others ≤ 1) and a converged power vector."""
    g = torch.Generator().manual_seed(seed)
    lin = SNLinear(fan_in, fan_out, sn=True, init_iters=1).double()
    q1, _ = torch.linalg.qr(torch.randn(fan_out, fan_out, generator=g, dtype=torch.float64))
    q2, _ = torch.linalg.qr(torch.randn(fan_in, fan_in, generator=g, dtype=torch.float64))
    k = min(fan_in, fan_out)
    sv = torch.cat([torch.tensor([3.0], dtype=torch.float64), torch.rand(k - 1, generator=g, dtype=torch.float64)])
    with torch.no_grad():
        lin.weight.copy_(q1[:, :k] @ torch.diag(sv) @ q2[:, :k].t())
        for _ in range(60):
            lin._power_step(F.normalize(lin.weight @ lin._sn_v, dim=0))
    return lin


def test_spectral_norm_sigma_and_power_iteration_schedule():
    lin = _sn_with_gap(40, 30, 0)
    x = torch.randn(5, 40, dtype=torch.float64)
    true_sigma = torch.linalg.matrix_norm(lin.weight, 2)
    torch.testing.assert_close(true_sigma, torch.tensor(3.0, dtype=torch.float64))
    torch.testing.assert_close(lin(x), x @ lin.weight.t() / true_sigma + lin.bias, rtol=1e-9, atol=1e-12)
    v0 = lin._sn_v.clone()
    with torch.no_grad():
        lin.weight.add_(0.3 * torch.randn_like(lin.weight))
        lin(x)
    assert torch.equal(lin._sn_v, v0)  # no update under no_grad
    lin(x).sum().backward()
    assert not torch.equal(lin._sn_v, v0)  # exactly one power step per training forward
    u = F.normalize(lin.weight.detach() @ v0, dim=0)
    torch.testing.assert_close(lin._sn_v, F.normalize(lin.weight.detach().t() @ u, dim=0))


def test_spectral_norm_gradient_matches_autograd_reference():
    lin = _sn_with_gap(12, 9, 1).eval()
    x = torch.randn(4, 12, dtype=torch.float64)
    lin(x).pow(2).sum().backward()
    W = lin.weight.detach().clone().requires_grad_(True)
    (x @ (W / torch.linalg.matrix_norm(W, 2)).t() + lin.bias.detach()).pow(2).sum().backward()
    torch.testing.assert_close(lin.weight.grad, W.grad, rtol=1e-7, atol=1e-10)


def test_big_head_gradient_buffer_matches_autograd():
    """Heads ≥ 2^20 weights write dW into a reused buffer; values, accumulation and deepcopy must be right."""
    torch.manual_seed(9)
    lin = SNLinear(1024, 1024, sn=True, init_iters=3, out_std=0.1, zero_bias=True).eval()
    x = torch.randn(5, 1024)
    ref_w = lin.weight.detach().clone().requires_grad_(True)
    sigma = torch.linalg.vector_norm(ref_w @ lin._sn_v)  # same σ estimate (eval: no power step)

    def ref_loss(w):
        return ((x @ w.t()) * (lin.gain / torch.linalg.vector_norm(w @ lin._sn_v)) + lin.bias.detach()).pow(2).sum()

    ref_loss(ref_w).backward()
    lin(x).pow(2).sum().backward()
    torch.testing.assert_close(lin.weight.grad, ref_w.grad, rtol=1e-4, atol=1e-6)
    buf = lin.weight.grad
    lin(x).pow(2).sum().backward()  # accumulates in place
    torch.testing.assert_close(lin.weight.grad, 2 * ref_w.grad, rtol=1e-4, atol=1e-6)
    lin.weight.grad = None  # zero_grad(set_to_none=True): the buffer is reused, not accumulated into
    lin(x).pow(2).sum().backward()
    assert lin.weight.grad.data_ptr() == buf.data_ptr()
    torch.testing.assert_close(lin.weight.grad, ref_w.grad, rtol=1e-4, atol=1e-6)
    assert "_grad_buf" not in copy.deepcopy(lin).__dict__
    assert sigma > 0
