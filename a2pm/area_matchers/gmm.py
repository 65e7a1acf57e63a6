"""Matching distributions for DMESA (SPEC 5.2-5.4): diagonal GMMs, finite-step EM, areas.

Batched over areas: a batch of mixtures is ``means N x K x 2``, ``variances
N x K x 2`` (diagonal covariances), ``weights N x K`` (0 for padding), so one
call handles every source area of an image.  Coordinates are edge coordinates
of one frame (the working frame of an image, where a patch is 8 px).

Diagonal covariances throughout **(choice)**: the paper's Sigma_k is diagonal,
and keeping the EM's M-step diagonal makes p(x) separable,
``p(x, y) = sum_k pi_k N(x | mu_kx, v_kx) N(y | mu_ky, v_ky)``, so the density on a
grid is one matrix product of ``K x H_g`` and ``K x W_g`` factors: memory
``O(K (H_g + W_g))`` per area, never ``K x H x W``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import torch

__all__ = [
    "Mixtures",
    "pack",
    "sample_observations",
    "em_diagonal",
    "density_grid",
    "largest_component_box",
]

_LOG_2PI = math.log(2 * math.pi)


@dataclass(frozen=True)
class Mixtures:
    """A batch of diagonal Gaussian mixtures (float64 tensors; padding has weight 0)."""

    means: torch.Tensor      # N x K x 2
    variances: torch.Tensor  # N x K x 2
    weights: torch.Tensor    # N x K, each row sums to 1 over its real components

    @classmethod
    def from_points(cls, points: Sequence[np.ndarray], variances: Sequence[np.ndarray],
                    device: torch.device | str = "cpu") -> "Mixtures":
        """One mixture per list entry: means ``points[i]`` (K_i x 2), isotropic variances
        ``variances[i]`` (K_i), equal weights ``1 / K_i`` (paper: pi_k = 1/K)."""
        means, mask = pack(points, (2,))
        var, _ = pack([np.repeat(np.asarray(v, dtype=np.float64)[:, None], 2, axis=1)
                       for v in variances], (2,), fill=1.0)
        counts = mask.sum(axis=1, keepdims=True)
        weights = np.where(mask, 1.0 / np.maximum(counts, 1), 0.0)
        t = lambda a: torch.from_numpy(a).to(device=device, dtype=torch.float64)  # noqa: E731
        return cls(t(means), t(var), t(weights))


def pack(arrays: Sequence[np.ndarray], tail: tuple[int, ...], fill: float = 0.0
         ) -> tuple[np.ndarray, np.ndarray]:
    """Stack ragged ``K_i x *tail`` arrays into ``N x K_max x *tail`` plus a ``N x K_max`` mask."""
    n = len(arrays)
    k = max(max((len(a) for a in arrays), default=0), 1)
    out = np.full((n, k, *tail), fill, dtype=np.float64)
    mask = np.zeros((n, k), dtype=bool)
    for i, a in enumerate(arrays):
        a = np.asarray(a, dtype=np.float64).reshape(-1, *tail)
        out[i, :len(a)] = a
        mask[i, :len(a)] = True
    return out, mask


def sample_observations(points: np.ndarray, variances: np.ndarray, per_point: int,
                        rng: np.random.Generator) -> np.ndarray:
    """``per_point`` draws from N(point, diag(v, v)) around each point: ``R x per_point x 2``."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    z = rng.standard_normal((len(points), per_point, 2))
    std = np.sqrt(np.asarray(variances, dtype=np.float64).reshape(-1, 1, 1))
    return points[:, None, :] + std * z


def em_diagonal(mix: Mixtures, samples: torch.Tensor, sample_mask: torch.Tensor, steps: int,
                min_variance: float = 1.0, neighbours: int = 16,
                max_elements: int = 2 ** 24) -> Mixtures:
    """``steps`` EM iterations of each mixture on its own observations.

    ``samples``: ``N x R x S x 2`` (float64): S draws around each of R reverse
    matches; ``sample_mask``: ``N x R`` (False = padding).  The mixtures are the
    initial parameters (SPEC 5.3: the forward GMM).

    E-step restricted to neighbours: the draws around one reverse match share
    the ``neighbours`` components whose initial means are nearest to that match,
    and get no responsibility from the others (exact when ``neighbours`` >= K;
    otherwise the components left out are farther from the draws' centre than
    every kept one, so their share is negligible).  Per match, coordinates are
    taken relative to the match, so the log-densities are one small float32
    matrix product (``S x 5`` by ``5 x L``) of well-conditioned terms.  Cost
    and memory O(R S L) per area instead of O(R S K).

    Only the real reverse matches are computed: the rows of all areas are packed
    into one list (the areas of an image have very different numbers of reverse
    matches, so padding them to the largest doubled the work), and the M-step sums
    each row's statistics into its own area's components.

    A component that receives no responsibility keeps its mean and variance and
    gets weight 0; variances are floored at ``min_variance``.  A mixture without
    observations is returned unchanged.  Rows go in chunks of at most
    ``max_elements`` numbers per ``rows x S x L`` block.
    """
    n, r, s, _ = samples.shape
    k = mix.means.shape[1]
    if steps <= 0 or n == 0 or r == 0:
        return mix
    nb = max(1, min(neighbours, k))
    has_data = sample_mask.any(1)[:, None]                       # N x 1
    rows = torch.nonzero(sample_mask.reshape(-1)).reshape(-1)    # the real (area, match) rows
    area = rows // r
    draws = samples.reshape(n * r, s, 2)[rows]                   # M x S x 2
    pts = draws.mean(1)                                          # M x 2: each match's centre
    local = draws - pts[:, None]
    # [x^2, y^2, x, y, 1] of each draw relative to its match
    feats = torch.cat([local * local, local, torch.ones_like(local[..., :1])], dim=2).float()
    # the nb live components of its own area nearest each match (flat indices into N*K)
    means = mix.means[area]                                      # M x K x 2
    dx, dy = pts[:, 0, None] - means[..., 0], pts[:, 1, None] - means[..., 1]
    d2 = dx * dx + dy * dy  # not a sum over a last axis of 2: torch is slow at those
    del means, dx, dy
    d2.masked_fill_(~(mix.weights[area] > 0), math.inf)
    idx = d2.topk(nb, dim=1, largest=False).indices + (area * k)[:, None]  # M x L
    del d2
    chunk = max(1, max_elements // max(1, s * max(nb, 5)))
    mu = mix.means.reshape(n * k, 2)
    v = mix.variances.reshape(n * k, 2)
    pi = mix.weights.reshape(n, k)
    for _ in range(steps):
        logw = torch.where(pi > 0, torch.log(pi.clamp_min(1e-300)), -1e4).reshape(-1)
        nk = mu.new_zeros(n * k)
        sx = mu.new_zeros(n * k, 2)
        sxx = mu.new_zeros(n * k, 2)
        for i0 in range(0, len(rows), chunk):
            sl = slice(i0, i0 + chunk)
            ix, p = idx[sl], pts[sl, None]
            mu_g = mu[ix] - p  # relative to the match
            v_g = v[ix]
            # Dead or padded components: a log-weight of -1e4 gives them no share.
            inv = 1.0 / v_g
            const = logw[ix] - 0.5 * (mu_g * mu_g * inv + torch.log(2 * math.pi * v_g)).sum(2)
            params = torch.cat([-0.5 * inv, mu_g * inv, const[..., None]], dim=2)
            logits = torch.bmm(feats[sl], params.float().transpose(1, 2))
            resp = torch.softmax(logits, dim=2)
            del logits
            # Per (match, component): sums of x^2, y^2, x, y, 1 over the draws (local frame).
            st = torch.bmm(resp.transpose(1, 2), feats[sl]).double()
            del resp
            cnt, s1, s2 = st[..., 4], st[..., 2:4], st[..., 0:2]
            flat = ix.reshape(-1)
            nk.index_add_(0, flat, cnt.reshape(-1))
            sx.index_add_(0, flat, (s1 + cnt[..., None] * p).reshape(-1, 2))
            sxx.index_add_(0, flat, (s2 + 2 * p * s1 + cnt[..., None] * p * p).reshape(-1, 2))
        got = ((nk > 1e-9).reshape(n, k) & has_data).reshape(-1)
        denom = nk.clamp_min(1e-9)[:, None]
        new_mu = sx / denom
        new_v = (sxx / denom - new_mu * new_mu).clamp_min(min_variance)
        mu = torch.where(got[:, None], new_mu, mu)
        v = torch.where(got[:, None], new_v, v)
        nk = nk.reshape(n, k)
        pi = torch.where(has_data, torch.where(got.reshape(n, k), nk, 0.0)
                         / nk.sum(1, keepdim=True).clamp_min(1e-9), pi)
    return Mixtures(mu.reshape(n, k, 2), v.reshape(n, k, 2), pi)


def density_grid(mix: Mixtures, frame_size: tuple[float, float], stride: float,
                 max_elements: int = 2 ** 24) -> torch.Tensor:
    """p(x) on grid points ``((i + 0.5) * stride, (j + 0.5) * stride)``: ``N x H_g x W_g``.

    Separable: one ``(H_g x K) @ (K x W_g)`` product per mixture, in chunks of
    mixtures holding at most ``max_elements`` numbers.
    """
    wg = max(1, int(math.ceil(frame_size[0] / stride)))
    hg = max(1, int(math.ceil(frame_size[1] / stride)))
    n = mix.weights.shape[0]
    dev = mix.means.device
    gx = (torch.arange(wg, dtype=torch.float64, device=dev) + 0.5) * stride
    gy = (torch.arange(hg, dtype=torch.float64, device=dev) + 0.5) * stride

    def factor(grid, mu, v):  # n x K x G
        return torch.exp(-0.5 * (grid[None, None] - mu[..., None]) ** 2 / v[..., None]) \
            / torch.sqrt(2 * math.pi * v[..., None])

    out = torch.empty(n, hg, wg, dtype=torch.float32, device=dev)
    # Only live components matter; float32 is ample for a map thresholded relative to its peak.
    live = int((mix.weights > 0).sum(1).max()) if n else 0
    order = torch.argsort((mix.weights > 0).to(torch.int8), dim=1, descending=True, stable=True)
    sel = order[:, :max(live, 1)]
    mu = torch.gather(mix.means, 1, sel[..., None].expand(-1, -1, 2))
    var = torch.gather(mix.variances, 1, sel[..., None].expand(-1, -1, 2))
    wts = torch.gather(mix.weights, 1, sel)
    k = sel.shape[1]
    chunk = max(1, max_elements // max(1, k * (wg + hg) + wg * hg))
    for i0 in range(0, n, chunk):
        sl = slice(i0, i0 + chunk)
        fx = factor(gx, mu[sl, :, 0], var[sl, :, 0])
        fy = factor(gy, mu[sl, :, 1], var[sl, :, 1]) * wts[sl, :, None]
        out[sl] = torch.bmm(fy.transpose(1, 2).float(), fx.float())
    return out


def largest_component_box(density: np.ndarray, threshold: float, stride: float
                          ) -> tuple[tuple[float, float, float, float], float] | None:
    """Normalise ``density`` (H_g x W_g) to a maximum of 1, threshold it, and return the
    bounding box (edge coordinates of the frame) of the largest 8-connected component
    above the threshold, with the share of the density's mass inside that component;
    None when nothing is above (an all-zero or non-finite density)."""
    peak = float(density.max()) if density.size else 0.0
    if not np.isfinite(peak) or peak <= 0:
        return None
    norm = density / peak
    mask = (norm >= threshold).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count < 2:
        return None
    sizes = stats[1:, cv2.CC_STAT_AREA]
    best = 1 + int(np.argmax(sizes))  # the first of equally large components
    x, y = stats[best, cv2.CC_STAT_LEFT], stats[best, cv2.CC_STAT_TOP]
    w, h = stats[best, cv2.CC_STAT_WIDTH], stats[best, cv2.CC_STAT_HEIGHT]
    box = (x * stride, y * stride, (x + w) * stride, (y + h) * stride)
    mass = float(norm[labels == best].sum() / norm.sum())
    return tuple(float(v) for v in box), mass
