"""Feature extractors in their inference form: BatchNorm folded into the convolutions, activations in place,
channels-last memory.

A registration runs the extractors in eval mode, where each BatchNorm is a fixed per-channel affine map that can
be folded into the convolution before it (``torch.fx``'s conv-bn fusion); an activation whose input nothing else
reads can overwrite it instead of allocating a new tensor (EfficientNet-Lite's 32 ReLU6s were a third of its
time); and depthwise and 1x1 convolutions run faster on channels-last tensors. The outputs equal the module's
own but for float round-off (about 1e-6);
how much faster it is: ``benchmarks/registration.py`` (docs/benchmarks.md).
"""

from __future__ import annotations

import logging

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.fx import GraphModule
from torch.fx.experimental.optimization import fuse

log = logging.getLogger(__name__)


class InferenceExtractor(nn.Module):
    """A feature extractor (eval mode) with BatchNorm folded in, run on channels-last inputs; returns what the
    extractor returns (a tuple of feature maps, or None in its place), as contiguous tensors."""

    def __init__(self, extractor: nn.Module) -> None:
        super().__init__()
        self.net = activations_in_place(fuse(extractor.eval())).to(memory_format=torch.channels_last)

    def forward(self, image: torch.Tensor):
        out = self.net(image.contiguous(memory_format=torch.channels_last))
        return tuple(None if o is None else o.contiguous() for o in out)


IN_PLACE_ACTIVATIONS = (F.relu6, F.relu, F.hardtanh)  # functional activations taking ``inplace=``


def activations_in_place(net: GraphModule) -> GraphModule:
    """``net`` with each functional activation (``IN_PLACE_ACTIVATIONS``) whose input is an intermediate result read
    by nothing else computed in place; the same values, without a new tensor per activation."""
    changed = 0
    for node in net.graph.nodes:
        if node.op != "call_function" or node.target not in IN_PLACE_ACTIVATIONS or not node.args:
            continue
        source = node.args[0]
        if isinstance(source, torch.fx.Node) and source.op in ("call_module", "call_function", "call_method") and len(source.users) == 1:
            node.kwargs = {**node.kwargs, "inplace": True}
            changed += 1
    if changed:
        net.recompile()
    return net


def inference_form(extractor: nn.Module) -> nn.Module:
    """:class:`InferenceExtractor` of ``extractor``, or ``extractor`` itself (in eval mode) where ``torch.fx``
    cannot trace it."""
    try:
        return InferenceExtractor(extractor)
    except Exception as e:  # an architecture fx cannot trace runs as it is
        log.debug("%s stays as it is: %s", type(extractor).__name__, e)
        return extractor.eval()


def to_inference_form(module: nn.Module, names: tuple[str, ...]) -> None:
    """Replace ``module``'s extractor attributes ``names`` by their :func:`inference_form` (one shared module
    stays shared). For inference only: the replaced modules no longer load a training state dict."""
    done: dict[int, nn.Module] = {}
    for name in names:
        original = getattr(module, name)
        if id(original) not in done:
            done[id(original)] = inference_form(original)
        setattr(module, name, done[id(original)])
