"""The extractors' inference form (localizer.inference): BatchNorm folded away, the same outputs."""

from __future__ import annotations

import pytest
import torch

from localizer.feature_extractor import FeatureExtractorConfig, build_feature_extractor
from localizer.inference import InferenceExtractor, inference_form, to_inference_form


def _with_running_statistics(extractor: torch.nn.Module, seed: int) -> torch.nn.Module:
    """``extractor`` with BatchNorm statistics and affine parameters far from the identity, so folding them matters."""
    g = torch.Generator().manual_seed(seed)
    for m in extractor.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.5)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) * 2 + 0.2)
            m.weight.data.copy_(torch.randn(m.num_features, generator=g))
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.3)
    return extractor.eval()


@pytest.mark.parametrize("backbone", ["small", "efficientnet-lite0"])
@pytest.mark.parametrize("confidence", [True, False])
def test_the_inference_form_folds_batchnorm_and_gives_the_same_features(backbone, confidence):
    torch.manual_seed(0)
    config = FeatureExtractorConfig(backbone=backbone, pretrained=False)
    extractor = _with_running_statistics(build_feature_extractor(config, confidence=confidence), seed=1)
    fast = inference_form(extractor)
    assert isinstance(fast, InferenceExtractor)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in extractor.modules())  # the original is left as it was
    image = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        want, got = extractor(image), fast(image)
    assert len(got) == len(want)
    for w, g in zip(want, got):
        if w is None:
            assert g is None
            continue
        assert g.shape == w.shape and g.is_contiguous()
        assert torch.allclose(g, w, rtol=1e-4, atol=1e-4 * float(w.abs().max()))


def test_one_shared_extractor_stays_shared():
    class Two(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.a = build_feature_extractor(FeatureExtractorConfig(), confidence=True)
            self.b = self.a

    two = Two()
    to_inference_form(two, ("a", "b"))
    assert isinstance(two.a, InferenceExtractor) and two.a is two.b


def test_a_convolution_and_its_activation_run_as_one_only_where_nothing_else_reads_the_convolution():
    """The ReLU6 after a convolution is fused into it (oneDNN applies it as it writes the output); a ReLU6 whose input
    another node also reads (a residual) stays a separate ReLU6 on a kept tensor, so the sum below stays what the
    module computes, under no_grad (oneDNN) and with gradients (the plain path) alike. EfficientNet-Lite's ReLU6s all fuse."""
    import torch.nn.functional as F
    from torch.fx import symbolic_trace

    from localizer.inference import ConvActivation, fuse_activations

    class Residual(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.first, self.second = torch.nn.Conv2d(3, 3, 3, padding=1), torch.nn.Conv2d(3, 3, 3, padding=1, groups=3)

        def forward(self, x):
            y = self.first(x)
            return F.relu6(self.second(y)) + F.relu6(y) + y  # the second relu6's input is read twice

    torch.manual_seed(0)
    module = Residual().eval()
    image = torch.randn(1, 3, 8, 8) * 4
    fast = fuse_activations(symbolic_trace(module))
    assert isinstance(fast.second, ConvActivation) and fast.second.post_op == "hardtanh"
    assert isinstance(fast.first, ConvActivation) and fast.first.post_op == "none"  # run by oneDNN, its ReLU6 apart
    assert [n.kwargs.get("inplace", False) for n in fast.graph.nodes if n.target is F.relu6] == [False]
    with torch.no_grad():
        want = module(image)
        assert torch.allclose(fast(image), want, rtol=0, atol=1e-5)
    assert torch.allclose(fast(image), want, rtol=0, atol=1e-5)
    lite = inference_form(build_feature_extractor(FeatureExtractorConfig(backbone="efficientnet-lite0", pretrained=False), confidence=True))
    assert not [n for n in lite.net.graph.nodes if n.target is F.relu6]
    assert sum(isinstance(m, ConvActivation) and m.post_op == "hardtanh" for m in lite.modules()) >= 16
