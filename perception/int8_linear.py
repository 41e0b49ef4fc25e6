"""int8 weights for CPU inference of the LVD network's large layers (fbgemm dynamic quantization).

At batch 1 the network's fully connected layers are matrix-vector products that read about 18 MB
of float32 weights per frame; the daemon runs the network 10 times a second, so between two frames
the weights leave the caches and each frame reads them from memory again: measured here, 3.3 ms
for the three largest layers on a cold cache against 1.3 ms with int8 weights (one scale per
output row, as `perception.weights` stores them; the activations quantized per call, in 7 bits:
see `forward`). The outputs move by at most 1.2e-3 in w and 8e-5 1/m in c against float32 on 60
rendered s-bend frames (2026-12-18; with 8-bit activations on a VNNI CPU it was 4e-4 and 3.4e-5).
The training code and its reports keep float32; only inference uses this.

torch's eager int8 kernels (`torch.ops.quantized`) are CPU only and deprecated in favour of
torchao, which is not a dependency here: `available()` says whether they run, and callers fall
back to float32 when they do not (a GPU, an engine without fbgemm).
"""

from __future__ import annotations

import copy
import warnings

import torch
from torch import Tensor, nn

from perception.lvd_net import LvdNet

ENGINES = ("x86", "fbgemm")  # the quantized engines with dynamic int8 linear on x86 CPUs


def available(device: torch.device | str = "cpu") -> bool:
    """Whether int8 inference runs here: a CPU device and an x86 quantized engine."""
    return torch.device(device).type == "cpu" and any(e in torch.backends.quantized.supported_engines for e in ENGINES)


class DynamicInt8Linear(nn.Module):
    """`y = x W^T + b` with W in int8, one symmetric scale per output row (|W| max / 127)."""

    def __init__(self, weight: Tensor, bias: Tensor | None) -> None:
        super().__init__()
        w = weight.detach().float()
        rows = w.shape[0]
        scale = (w.abs().amax(dim=1) / 127.0).clamp_min(1e-12).double()
        with warnings.catch_warnings():  # the eager quantized tensor API is deprecated (see above)
            warnings.simplefilter("ignore")
            qweight = torch.quantize_per_channel(w, scale, torch.zeros(rows, dtype=torch.long), 0, torch.qint8)
            self._packed = torch.ops.quantized.linear_prepack(qweight, None if bias is None else bias.detach().float())
        self.in_features = int(w.shape[1])
        self.out_features = rows

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() == 1:  # the kernel wants a batch dimension; nn.Linear takes a single vector too
            return self.forward(x.unsqueeze(0)).squeeze(0)
        # reduce_range: activations in 7 bits. AVX2 kernels (no VNNI) add pairs of u8 x s8 products in
        # int16 and saturate with 8-bit activations (measured on an AMD EPYC: error 17 % of the output
        # range, against 1.4 % with it); torch's own dynamic Linear does the same on x86. Always on, so
        # every x86 CPU computes the same outputs (replays match across machines).
        out: Tensor = torch.ops.quantized.linear_dynamic(x, self._packed, True)
        return out

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, int8"


def _from_linear(layer: nn.Linear) -> DynamicInt8Linear:
    return DynamicInt8Linear(layer.weight, layer.bias)


def quantize_for_inference(net: LvdNet) -> LvdNet:
    """A copy of `net` for CPU inference: the 1536-unit layer (both parts), the reduction to 1024
    and the two heads' LSTM input projections in int8. Raises RuntimeError where `available()` is
    False. The copy is for inference only (no gradients flow through the int8 layers)."""
    if not available(next(net.parameters()).device):
        raise RuntimeError("int8 inference needs a CPU device and torch's x86/fbgemm quantized engine")
    qnet = copy.deepcopy(net).eval()
    qnet.project_frame = _from_linear(net.project_frame)  # type: ignore[assignment]
    qnet.project_context = _from_linear(net.project_context)  # type: ignore[assignment]
    qnet.reduce = _from_linear(net.reduce)  # type: ignore[assignment]
    with torch.no_grad():
        heads = qnet._head_weights()
    qnet.head_input = DynamicInt8Linear(heads.w_ih, heads.bias)
    return qnet
