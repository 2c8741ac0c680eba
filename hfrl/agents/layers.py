"""Building blocks of the hypernetworks (paper §2.3, Appendix B): the spectral-normalised linear layer
(Miyato et al. 2018) on every linear map of the encoders and heads, the MLP encoder's residual block, and the
activations σ_ℓ of the generated networks (eq. ``eq:target_fwd``).
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F


class SNLinear(nn.Module):
    """``y = gain · (W / σ(W)) x + c`` with σ from one power iteration per training forward.

    The power-iteration vector v is folded into the forward GEMM as an extra input row, so ``W v`` (needed for
    σ = u·Wv with u = Wv/‖Wv‖) costs no extra pass over W and W/σ is never materialised: the result is
    ``(x Wᵀ) · gain/σ``. Gradients flow through σ as in torch's spectral_norm (u, v treated as constants).
    With ``sn=False`` it is a plain linear map whose weights are initialised to the same output scale.
    """

    def __init__(self, fan_in: int, fan_out: int, gain: float = 1.0, sn: bool = True, init_iters: int = 10,
                 out_std: Optional[float] = None, zero_bias: bool = False, bias_std: Optional[float] = None):
        super().__init__()
        self.fan_in, self.fan_out, self.sn = fan_in, fan_out, sn
        bound = 1.0 / math.sqrt(fan_in)  # torch's nn.Linear default (kaiming_uniform with a=√5) bounds
        w = torch.empty(fan_out, fan_in).uniform_(-bound, bound)
        if out_std is not None:
            if sn:
                # entries of W/σ have std ≈ 1/(√m+√n) (Marchenko–Pastur edge), so a unit-rms input of size n
                # gives outputs of std √n/(√m+√n); this gain restores the requested std.
                gain = out_std * (math.sqrt(fan_out) + math.sqrt(fan_in)) / math.sqrt(fan_in)
            else:
                w = w * (out_std * math.sqrt(3.0))  # uniform entries of std out_std/√n
                gain = 1.0
        self.gain = float(gain)
        self.weight = nn.Parameter(w)
        if bias_std is not None:  # uniform entries of that std
            bias = torch.empty(fan_out).uniform_(-math.sqrt(3.0) * bias_std, math.sqrt(3.0) * bias_std)
        else:
            bias = torch.zeros(fan_out) if zero_bias else torch.empty(fan_out).uniform_(-bound, bound)
        self.bias = nn.Parameter(bias)
        if sn:
            v = F.normalize(torch.randn(fan_in), dim=0)
            self.register_buffer("_sn_v", v)
            with torch.no_grad():
                for _ in range(init_iters):
                    self._power_step(F.normalize(self.weight @ self._sn_v, dim=0))

    def __getstate__(self):
        # the reusable gradient buffer is scratch memory: deepcopy (target networks) and pickling skip it
        state = self.__dict__.copy()
        state.pop("_grad_buf", None)
        return state

    @torch.no_grad()
    def _power_step(self, u: torch.Tensor) -> None:
        self._sn_v.copy_(F.normalize(self.weight.t() @ u, dim=0, eps=1e-12))

    def sigma(self) -> torch.Tensor:
        return torch.linalg.vector_norm(self.weight @ self._sn_v)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.sn:
            return F.linear(x, self.weight * self.gain if self.gain != 1.0 else self.weight, self.bias)
        v = self._sn_v.to(x.dtype)
        xa = torch.cat([x, v[None]], 0)
        if (self.weight.numel() >= _BIG_HEAD and self.weight.device.type == "cpu" and self.weight.requires_grad
                and torch.is_grad_enabled()  # CUDA's caching allocator has no page-fault problem
                and not torch.compiler.is_compiling()):  # its backward writes .grad itself: not traceable
            y = _MatmulIntoGrad.apply(xa, self.weight, self)  # (U+1, m): last row is W v
        else:
            y = xa @ self.weight.t()
        # split, not y[:-1] and y[-1]: their backward zero-fills two full (U+1, m) gradients and adds them (9 % of
        # the profiler's self time in a loaded cpu-profile step); split's backward places both parts, same values
        yw, wv = torch.split(y, [y.shape[0] - 1, 1])
        wv = wv.reshape(-1)
        u = F.normalize(wv.detach(), dim=0, eps=1e-12)
        sigma = torch.dot(u, wv)
        if self.training and torch.is_grad_enabled():
            self._power_step(u)  # one power iteration per training forward (= per generate call)
        return torch.addcmul(self.bias, yw, (self.gain / sigma).expand(1))


#: CPU weights at least this large get their gradient written into a persistent per-module buffer (below)
_BIG_HEAD = 1 << 20


class _MatmulIntoGrad(torch.autograd.Function):
    """y = x Wᵀ whose backward writes dL/dW = gᵀ x straight into W.grad.

    On CPU a fresh 70–75 MB gradient per big head and step is page-faulted in on every write, which made the
    thin (K = U + 1) gradient GEMMs 4–5× slower than the same GEMM into warm memory. The module keeps one
    buffer per head and reuses it whenever ``W.grad`` is None (``zero_grad(set_to_none=True)``, the
    default); if ``W.grad`` already exists the gradient is accumulated in place, as autograd would do. The
    gradient is delivered through ``.grad`` only (``loss.backward()``), not as a return value of
    ``torch.autograd.grad`` — the trainer uses ``backward()``.
    """

    @staticmethod
    def forward(ctx, x, weight, module):
        ctx.save_for_backward(x, weight)
        ctx.module = module
        return x @ weight.t()

    @staticmethod
    def backward(ctx, g):
        x, weight = ctx.saved_tensors
        g = g.to(weight.dtype)  # under autocast the output (hence g) is bfloat16; gradients stay in the weight dtype
        gx = (g @ weight).to(x.dtype) if ctx.needs_input_grad[0] else None
        x = x.to(weight.dtype)
        param = ctx.module.weight
        if param.grad is None:
            buf = getattr(ctx.module, "_grad_buf", None)
            if buf is None or buf.shape != param.shape or buf.dtype != param.dtype or buf.device != param.device:
                buf = torch.empty_like(param)
                ctx.module._grad_buf = buf
            torch.mm(g.t(), x, out=buf)
            param.grad = buf
        else:
            param.grad.addmm_(g.t(), x)
        return gx, None, None


class ResBlock(nn.Module):
    """x + Linear(ReLU(Linear(ReLU(x)))) (reference-facts MLP layout)."""

    def __init__(self, width: int, sn: bool, iters: int):
        super().__init__()
        self.l1 = SNLinear(width, width, sn=sn, init_iters=iters)
        self.l2 = SNLinear(width, width, sn=sn, init_iters=iters)

    def forward(self, x):
        return x + self.l2(F.relu(self.l1(F.relu(x))))


def activation(name: str, x: torch.Tensor) -> torch.Tensor:
    """σ_ℓ of a generated layer by name: "relu", "silu", "softsign", "tanh"; anything else is the identity."""
    if name == "relu":
        return F.relu(x)
    if name == "silu":
        return F.silu(x)
    if name == "softsign":
        return F.softsign(x)
    if name == "tanh":
        return torch.tanh(x)
    return x
