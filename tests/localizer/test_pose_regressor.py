import pytest
import torch

from localizer.pose_regressor import PoseRegressor, PoseRegressorConfig, SwinBlock


def test_shape_and_gradient():
    net = PoseRegressor(PoseRegressorConfig(in_channels=8, embed_dim=24, window_size=4, num_heads=2))
    x = torch.randn(2, 8, 32, 32, requires_grad=True)
    y = net(x)
    assert y.shape == (2, 3)
    y.sum().backward()
    assert x.grad is not None and float(x.grad.abs().sum()) > 0


def test_shifted_windows_never_attend_across_the_wrap():
    torch.manual_seed(0)
    block = SwinBlock(dim=8, window=4, heads=2, shift=2, mlp_ratio=2.0).eval()
    x = torch.randn(1, 8, 8, 8)
    base = block(x)
    # Rows 6, 7, 0, 1 share one shifted window only through the cyclic wrap, which the mask forbids:
    # changing row 7 changes row 6 (same region) but not row 0.
    x2 = x.clone()
    x2[:, 7] += torch.randn(8, 8)  # not a constant: LayerNorm would remove it
    out = block(x2)
    torch.testing.assert_close(out[:, 0], base[:, 0])
    assert not torch.allclose(out[:, 6], base[:, 6])


def test_rejects_grids_that_do_not_tile():
    net = PoseRegressor(PoseRegressorConfig(in_channels=4, window_size=8))
    with pytest.raises(ValueError, match="multiple of the window"):
        net(torch.randn(1, 4, 36, 36))
