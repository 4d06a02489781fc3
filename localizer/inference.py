"""Feature extractors in their inference form: BatchNorm folded into the convolutions, activations in place,
channels-last memory.

A registration runs the extractors in eval mode, where each BatchNorm is a fixed per-channel affine map that can
be folded into the convolution before it (``torch.fx``'s conv-bn fusion); the ReLU6 after a convolution can be
applied by oneDNN as the convolution writes its output (EfficientNet-Lite's 32 ReLU6s, each a pass over its
tensor, were a third of its time with glibc's default allocator); and depthwise and 1x1 convolutions run faster on
channels-last tensors. The outputs equal the module's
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
        self.net = fuse_activations(fuse(extractor.eval())).to(memory_format=torch.channels_last)

    def forward(self, image: torch.Tensor):
        out = self.net(image.contiguous(memory_format=torch.channels_last))
        return tuple(None if o is None else o.contiguous() for o in out)


IN_PLACE_ACTIVATIONS = (F.relu6, F.relu, F.hardtanh)  # functional activations taking ``inplace=``
#: oneDNN's convolution with an activation applied as it writes its output (what torch.compile's CPU backend calls);
#: None where this torch build lacks it.
_CONV_POINTWISE = (
    getattr(getattr(torch.ops, "mkldnn", None), "_convolution_pointwise", None) if torch.backends.mkldnn.is_available() else None
)
FUSABLE_ACTIVATIONS = {F.relu6: ("hardtanh", [0.0, 6.0]), F.relu: ("relu", [])}  # -> oneDNN's post-op and its scalars


class ConvActivation(nn.Module):
    """A 2-D convolution and the activation after it (None: none) in one oneDNN call on the CPU: the same values, the
    activation applied to each output as it is written instead of in a second pass over the tensor. Elsewhere (or
    where gradients are recorded) the convolution and the activation one after the other."""

    def __init__(self, conv: nn.Conv2d, activation=None) -> None:
        super().__init__()
        self.conv, self.activation = conv, activation
        self.post_op, self.scalars = ("none", []) if activation is None else FUSABLE_ACTIVATIONS[activation]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = self.conv
        if _CONV_POINTWISE is not None and x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_grad_enabled():
            return _CONV_POINTWISE(
                x, c.weight, c.bias, list(c.padding), list(c.stride), list(c.dilation), c.groups, self.post_op, self.scalars, ""
            )
        y = c(x)
        return y if self.activation is None else self.activation(y)


def _plain_conv(net: GraphModule, node: torch.fx.Node) -> bool:
    if node.op != "call_module":
        return False
    conv = net.get_submodule(node.target)
    return type(conv) is nn.Conv2d and conv.padding_mode == "zeros" and isinstance(conv.padding, tuple)


def _replace_module(net: GraphModule, target: str, module: nn.Module) -> None:
    parent, _, leaf = target.rpartition(".")
    setattr(net.get_submodule(parent) if parent else net, leaf, module)


def fuse_activations(net: GraphModule) -> GraphModule:
    """``net`` with each plain convolution run by oneDNN (:class:`ConvActivation`), fused with the ReLU6 or ReLU after
    it where nothing else reads the convolution's output, and each other functional activation
    (``IN_PLACE_ACTIVATIONS``) whose input nothing else reads computed in place; the same values."""
    for node in list(net.graph.nodes):
        if node.op != "call_function" or node.target not in IN_PLACE_ACTIVATIONS or not node.args:
            continue
        source = node.args[0]
        if not isinstance(source, torch.fx.Node):
            continue
        fusable = node.target in FUSABLE_ACTIVATIONS and len(node.args) == 1 and not node.kwargs.get("inplace")
        if fusable and _plain_conv(net, source) and len(source.users) == 1:
            _replace_module(net, source.target, ConvActivation(net.get_submodule(source.target), node.target))
            node.replace_all_uses_with(source)
            net.graph.erase_node(node)
        elif source.op in ("call_module", "call_function", "call_method") and len(source.users) == 1:
            node.kwargs = {**node.kwargs, "inplace": True}
    for node in net.graph.nodes:  # the convolutions with no activation fused
        if _plain_conv(net, node):
            _replace_module(net, node.target, ConvActivation(net.get_submodule(node.target)))
    net.graph.lint()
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
