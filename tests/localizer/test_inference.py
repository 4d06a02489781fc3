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


def test_an_activation_runs_in_place_only_where_nothing_else_reads_its_input():
    """EfficientNet-Lite's ReLU6s overwrite their convolution's output; an activation whose input another node
    also reads (a residual) keeps it, so the sum below stays what the module computes."""
    import torch.nn.functional as F
    from torch.fx import symbolic_trace

    from localizer.inference import activations_in_place

    class Residual(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 3, 3, padding=1)

        def forward(self, x):
            y = self.conv(x)
            return F.relu6(self.conv(y)) + F.relu6(y) + y  # the second relu6's input is read twice

    torch.manual_seed(0)
    module = Residual().eval()
    image = torch.randn(1, 3, 8, 8) * 4
    with torch.no_grad():
        want = module(image)
        fast = activations_in_place(symbolic_trace(module))
        got = fast(image)
    in_place = [n.kwargs.get("inplace", False) for n in fast.graph.nodes if n.target is F.relu6]
    assert in_place == [True, False]
    assert torch.equal(got, want)
    lite = inference_form(build_feature_extractor(FeatureExtractorConfig(backbone="efficientnet-lite0", pretrained=False), confidence=True))
    relus = [n for n in lite.net.graph.nodes if n.target is F.relu6]
    assert len(relus) >= 16 and all(n.kwargs.get("inplace") for n in relus)
