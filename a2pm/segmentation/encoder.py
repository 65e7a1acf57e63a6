"""MobileSAM's TinyViT image encoder run at any input size.

The stock encoder takes a 1024x1024 square (the image resized so that its longer
side is 1024, then zero-padded).  Every part of TinyViT except the bookkeeping of
its stage resolutions works at any size (windowed attention pads internally), so
this module runs the same weights on an unpadded, smaller input: a 640x480 image
at 640x480 costs about a third of the stock 1024x1024 pass.  The embedding has
one token per 16x16 pixels of the input.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["encode_tinyvit", "embedding_shape"]


def embedding_shape(height: int, width: int) -> tuple[int, int]:
    """Token grid of the embedding for an input of ``height x width`` pixels."""
    h, w = height, width
    for _ in range(4):  # two stride-2 convs in the patch embedding, two patch mergings
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


def _merge(merging, x: torch.Tensor, hw: tuple[int, int]) -> tuple[torch.Tensor, tuple[int, int]]:
    if x.ndim == 3:
        x = x.view(x.shape[0], hw[0], hw[1], -1).permute(0, 3, 1, 2)
    x = merging.act(merging.conv1(x))
    x = merging.act(merging.conv2(x))
    x = merging.conv3(x)
    out_hw = (x.shape[2], x.shape[3])
    return x.flatten(2).transpose(1, 2), out_hw


def _block(blk, x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    H, W = hw
    B, L, C = x.shape
    ws = blk.window_size
    res = x
    if H == ws and W == ws:
        x = blk.attn(x)
    else:
        x = x.view(B, H, W, C)
        pad_b, pad_r = (ws - H % ws) % ws, (ws - W % ws) % ws
        if pad_b or pad_r:
            x = F.pad(x, (0, 0, 0, pad_r, 0, pad_b))
        pH, pW = H + pad_b, W + pad_r
        nH, nW = pH // ws, pW // ws
        x = x.view(B, nH, ws, nW, ws, C).transpose(2, 3).reshape(B * nH * nW, ws * ws, C)
        x = blk.attn(x)
        x = x.view(B, nH, nW, ws, ws, C).transpose(2, 3).reshape(B, pH, pW, C)
        if pad_b or pad_r:
            x = x[:, :H, :W].contiguous()
        x = x.view(B, L, C)
    x = res + x
    x = x.transpose(1, 2).reshape(B, C, H, W)
    x = blk.local_conv(x)
    x = x.view(B, C, L).transpose(1, 2)
    return x + blk.mlp(x)


def encode_tinyvit(encoder, x: torch.Tensor) -> torch.Tensor:
    """Image embedding ``(B, 256, H/16, W/16)`` of a normalised ``(B, 3, H, W)`` input."""
    x = encoder.patch_embed(x)
    hw = (x.shape[2], x.shape[3])
    layer0 = encoder.layers[0]
    for blk in layer0.blocks:
        x = blk(x)
    x, hw = _merge(layer0.downsample, x, hw)
    for layer in encoder.layers[1:]:
        for blk in layer.blocks:
            x = _block(blk, x, hw)
        if layer.downsample is not None:
            x, hw = _merge(layer.downsample, x, hw)
    B, _, C = x.shape
    x = x.view(B, hw[0], hw[1], C).permute(0, 3, 1, 2)
    return encoder.neck(x)
