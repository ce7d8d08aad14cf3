"""Differentiable SSIM with an 11 x 11 Gaussian window (sigma 1.5), as a separable depthwise convolution.

Follows the convention of the Inria 3D Gaussian-splatting loss: the local statistics are Gaussian-
weighted means computed with zero padding ("same" size output), ``C1 = (0.01 L)^2``, ``C2 = (0.03 L)^2``
with ``L`` the data range, and the SSIM map is averaged over pixels and channels. ``padding="valid"``
averages only over windows fully inside the image (the pytorch-msssim / scikit-image convention).
The five statistics (x, y, x^2, y^2, xy) go through one pair of 1D convolutions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

_WINDOWS: dict = {}


def gaussian_window(size: int = 11, sigma: float = 1.5, device="cpu", dtype=torch.float32) -> Tensor:
    """Normalised 1D Gaussian window of ``size`` taps."""
    key = (size, sigma, str(device), dtype)
    w = _WINDOWS.get(key)
    if w is None:
        x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
        w = torch.exp(-(x**2) / (2.0 * sigma**2))
        w = (w / w.sum()).to(device=device, dtype=dtype)
        _WINDOWS[key] = w
    return w


def ssim_map(x: Tensor, y: Tensor, window_size: int = 11, sigma: float = 1.5, data_range: float = 1.0,
             padding: str = "same") -> Tensor:
    """Per-pixel SSIM of images ``x``, ``y`` (B, C, H, W); returns (B, C, H', W')."""
    if x.shape != y.shape or x.dim() != 4:
        raise ValueError(f"ssim expects two (B, C, H, W) tensors of one shape, got {tuple(x.shape)}, {tuple(y.shape)}")
    if padding not in ("same", "valid"):
        raise ValueError(f"padding must be 'same' or 'valid', got {padding!r}")
    B, C, H, W = x.shape
    w = gaussian_window(window_size, sigma, x.device, x.dtype)
    pad = window_size // 2 if padding == "same" else 0
    stats = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # (B, 5C, H, W)
    k = 5 * C
    stats = F.conv2d(stats, w.view(1, 1, -1, 1).expand(k, 1, window_size, 1), padding=(pad, 0), groups=k)
    stats = F.conv2d(stats, w.view(1, 1, 1, -1).expand(k, 1, 1, window_size), padding=(0, pad), groups=k)
    mu_x, mu_y, exx, eyy, exy = stats.split(C, dim=1)
    c1 = (0.01 * data_range) ** 2
    c2 = (0.03 * data_range) ** 2
    mu_xx, mu_yy, mu_xy = mu_x * mu_x, mu_y * mu_y, mu_x * mu_y
    s_xx, s_yy, s_xy = exx - mu_xx, eyy - mu_yy, exy - mu_xy
    num = (2.0 * mu_xy + c1) * (2.0 * s_xy + c2)
    den = (mu_xx + mu_yy + c1) * (s_xx + s_yy + c2)
    return num / den


def ssim(x: Tensor, y: Tensor, window_size: int = 11, sigma: float = 1.5, data_range: float = 1.0,
         padding: str = "same") -> Tensor:
    """Mean SSIM of (B, C, H, W) images (a differentiable scalar; 1 for identical images)."""
    return ssim_map(x, y, window_size, sigma, data_range, padding).mean()


def ssim_hwc(x: Tensor, y: Tensor, **kw) -> Tensor:
    """Mean SSIM of channels-last images (..., H, W, C), e.g. the rasterizer's (V, H, W, 3) output."""
    H, W, C = x.shape[-3:]
    xb = x.reshape(-1, H, W, C).permute(0, 3, 1, 2)
    yb = y.reshape(-1, H, W, C).permute(0, 3, 1, 2)
    return ssim(xb, yb, **kw)
