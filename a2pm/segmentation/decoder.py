"""SAM's mask decoder, rearranged for many point prompts on one image.

The stock decoder repeats the image embedding for every prompt and runs the
two-way transformer on ``(prompts, tokens, 256)`` tensors.  The same arithmetic,
reordered, gets the same masks with far less work:

- Everything that does not depend on the prompt is computed once per image
  (:meth:`FastMaskDecoder.prepare`): the image-side keys, values and queries of
  the first block, whose image tokens are the same for every prompt.
- An attention from 7 prompt tokens to N image tokens never projects the N image
  tokens: the projection is folded into the 7 queries (``q W_k`` then a product
  with the raw tokens), and a softmax-weighted sum commutes with the value
  projection.  An attention from N image tokens to 7 prompt tokens folds the
  output projection into the 7 values (a rank-56 update).
- The image-to-prompt attention's logits are laid out ``(B, heads, 7, N)``, so its
  softmax over the 7 prompt tokens is element-wise work across rows of N
  contiguous numbers (torch's softmax kernel is 6x slower on rows of 7, and
  reducing over 7 numbers at a time was 8-23 % of the decoder), and the two
  transposed convolutions run as channel-last matrix products (no layout copies).
- Masks can be decoded at a coarser stride than the stock 4 px of the encoder
  input: the last (stride 8) or both (stride 16) 2x2 transposed convolutions are
  then applied with their kernels averaged over the skipped sub-pixels.  (Pooling
  the image tokens instead, 2x2, was measured to lose most boxes at 640x480.)

Inputs are point prompts (one positive point each); outputs are the three
multimask logits and their predicted IoU, as with ``multimask_output=True``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["FastMaskDecoder", "DecoderContext"]


@dataclass(frozen=True)
class DecoderContext:
    """Per-image tensors shared by all prompts (see :meth:`FastMaskDecoder.prepare`)."""

    src: torch.Tensor       # (N, 256) image tokens + dense no-mask embedding
    pe: torch.Tensor        # (N, 256) positional encoding of the tokens
    k1: torch.Tensor        # (8, N, 16) block-0 token->image keys
    v1: torch.Tensor        # (8, N, 16) block-0 token->image values
    q1: torch.Tensor        # (N, 128) block-0 image->token queries (pre-scaled)
    grid: tuple[int, int]   # (h, w) token grid
    input_side: float       # longer side of the encoder input, in its pixels


# the prompt tokens are [IoU, mask 0..3, point, padding]; of the transformer's outputs
# only IoU and masks 1..3 are read
_READ_TOKENS = [0, 2, 3, 4]


def _heads(x: torch.Tensor, n: int) -> torch.Tensor:
    """(..., T, C) -> (..., n, T, C/n)."""
    *lead, t, c = x.shape
    return x.reshape(*lead, t, n, c // n).transpose(-3, -2)


def _softmax_tokens(x: torch.Tensor) -> torch.Tensor:
    """Softmax of ``(B, heads, T, N)`` logits over the T prompt tokens (axis 2): each
    step works on whole rows of N image tokens, not on rows of T numbers."""
    x = x - x.amax(dim=2, keepdim=True)
    x = x.exp_()
    return x.div_(x.sum(dim=2, keepdim=True))


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(..., n, T, d) -> (..., T, n*d)."""
    *lead, n, t, d = x.shape
    return x.transpose(-3, -2).reshape(*lead, t, n * d)


class FastMaskDecoder:
    """Batched point-prompt decoding with a SAM model's prompt encoder and mask decoder."""

    def __init__(self, sam: torch.nn.Module, mask_stride: int = 4):
        if mask_stride not in (4, 8, 16):
            raise ValueError(f"mask_stride must be 4, 8 or 16, got {mask_stride!r}")
        factor = 16 // mask_stride  # mask cells per token side
        self.sam = sam
        self.pe_layer = sam.prompt_encoder.pe_layer
        self.dec = sam.mask_decoder
        self.tr = self.dec.transformer
        if len(self.tr.layers) != 2:
            raise ValueError("expected SAM's two-block two-way transformer")
        self.mask_stride = mask_stride
        self._upscale = self._build_upscale(factor)

    # ---------------------------------------------------------------- helpers
    def _build_upscale(self, factor: int):
        """Channel-last weights of the two 2x2 transposed convolutions.

        A 2x2 stride-2 transposed convolution maps each input token to 4 output
        sub-pixels independently, so it is a linear layer to ``4 * out`` channels;
        at a coarser mask stride the kernel is averaged over the skipped sub-pixels.
        """
        up = self.dec.output_upscaling
        ct1, ln, ct2 = up[0], up[1], up[3]
        w1 = ct1.weight.permute(0, 2, 3, 1)  # (256, 2, 2, 64)
        w2 = ct2.weight.permute(0, 2, 3, 1)  # (64, 2, 2, 32)
        if factor == 1:
            w1 = w1.mean(dim=(1, 2), keepdim=True)
        if factor <= 2:  # averaging the first kernel instead loses far more boxes
            w2 = w2.mean(dim=(1, 2), keepdim=True)
        s1 = w1.shape[1]
        s2 = w2.shape[1]
        return {
            "w1": w1.reshape(w1.shape[0], -1).contiguous(), "b1": ct1.bias.repeat(s1 * s1),
            "ln_w": ln.weight, "ln_b": ln.bias, "ln_eps": ln.eps,
            "w2": w2.reshape(w2.shape[0], -1).contiguous(), "b2": ct2.bias.repeat(s2 * s2),
            "s1": s1, "s2": s2,
        }

    def masks(self, keys: torch.Tensor, hyper: torch.Tensor, grid: tuple[int, int],
              ) -> torch.Tensor:
        """Mask logits (B, 3, h*s, w*s) from image tokens (B, N, 256) and hypernetwork
        outputs (B, 3, 32) of :meth:`decode_tokens` (any subset of its prompts);
        s = 4, 2 or 1 cells per token for stride 4, 8, 16."""
        u = self._upscale
        B, N, _ = keys.shape
        s1, s2 = u["s1"], u["s2"]
        y = torch.addmm(u["b1"], keys.reshape(B * N, -1), u["w1"])          # (BN, s1*s1*64)
        y = y.view(B * N * s1 * s1, -1)
        y = F.gelu(F.layer_norm(y, (y.shape[1],), u["ln_w"], u["ln_b"], u["ln_eps"]))
        z = F.gelu(torch.addmm(u["b2"], y, u["w2"]))                        # (BN s1^2, s2^2*32)
        z = z.view(B, N * s1 * s1 * s2 * s2, -1)                            # (B, cells, 32)
        m = torch.bmm(z, hyper.transpose(1, 2))                             # (B, cells, 3)
        h, w = grid
        m = m.view(B, h, w, s1, s1, s2, s2, 3).permute(0, 7, 1, 3, 5, 2, 4, 6)
        return m.reshape(B, 3, h * s1 * s2, w * s1 * s2)

    def _pe(self, coords: torch.Tensor) -> torch.Tensor:
        """Positional encoding of coordinates normalised to [0, 1] (x, y)."""
        return self.pe_layer._pe_encoding(coords)

    # ---------------------------------------------------------------- per image
    @torch.inference_mode()
    def prepare(self, embedding: torch.Tensor, input_side: float) -> DecoderContext:
        """Per-image work for an embedding ``(1, 256, h, w)`` of an input whose longer
        side is ``input_side`` pixels (the image sits at the top left, as in SAM)."""
        _, c, h, w = embedding.shape
        dev, dt = embedding.device, embedding.dtype
        side = input_side / 16.0  # token grid of the square SAM was trained on
        # token centres in the unit square SAM was trained on (image at its top left)
        ys = (torch.arange(h, device=dev, dtype=torch.float32) + 0.5) / side
        xs = (torch.arange(w, device=dev, dtype=torch.float32) + 0.5) / side
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1)  # (h, w, 2)
        pe = self._pe(grid).reshape(h * w, c).to(dt)
        dense = self.sam.prompt_encoder.no_mask_embed.weight.reshape(1, c).to(dt)
        src = embedding[0].flatten(1).t() + dense  # (N, 256)
        blk = self.tr.layers[0]
        a, nh = blk.cross_attn_token_to_image, blk.cross_attn_token_to_image.num_heads
        k1 = _heads(a.k_proj(src + pe), nh)
        v1 = _heads(a.v_proj(src), nh)
        b = blk.cross_attn_image_to_token
        q1 = _heads(b.q_proj(src + pe), b.num_heads) / math.sqrt(b.internal_dim // b.num_heads)
        return DecoderContext(src=src.contiguous(), pe=pe.contiguous(), k1=k1.contiguous(),
                              v1=v1.contiguous(), q1=_merge_heads(q1).contiguous(), grid=(h, w),
                              input_side=float(input_side))

    # ---------------------------------------------------------------- per prompt
    def _tokens(self, ctx: DecoderContext, points: torch.Tensor) -> torch.Tensor:
        pe_enc = self.sam.prompt_encoder
        n = points.shape[0]
        coords = (points.to(torch.float32) + 0.5) / ctx.input_side
        pt = self._pe(coords) + pe_enc.point_embeddings[1].weight
        pad = pe_enc.not_a_point_embed.weight.expand(n, -1)
        out = torch.cat([self.dec.iou_token.weight, self.dec.mask_tokens.weight], dim=0)
        out = out.unsqueeze(0).expand(n, -1, -1)
        return torch.cat([out, pt[:, None, :].to(out.dtype), pad[:, None, :]], dim=1)

    @staticmethod
    def _token_to_image(a, q: torch.Tensor, keys_pe: torch.Tensor, keys: torch.Tensor,
                        ) -> torch.Tensor:
        """Attention of the prompt tokens ``q`` (B, T, C) to per-prompt image tokens
        (B, N, C), without projecting the N image tokens."""
        nh = a.num_heads
        d = a.internal_dim // nh
        B, T, C = q.shape
        qh = _heads(a.q_proj(q), nh) / math.sqrt(d)                  # (B, nh, T, d)
        wk = a.k_proj.weight.view(nh, d, C)                           # (nh, d, C)
        qt = torch.matmul(qh, wk).reshape(B, nh * T, C)               # (B, nh*T, C)
        # the key bias adds a per-row constant: no effect on the softmax
        attn = torch.softmax(torch.bmm(qt, keys_pe.transpose(1, 2)), dim=-1)  # (B, nh*T, N)
        ak = torch.bmm(attn, keys).view(B, nh, T, C)                 # (B, nh, T, C)
        wv = a.v_proj.weight.view(nh, d, C)
        vals = torch.matmul(ak, wv.transpose(1, 2)) + a.v_proj.bias.view(nh, 1, d)
        return a.out_proj(_merge_heads(vals))

    @staticmethod
    def _image_to_token(a, img_q: torch.Tensor | None, keys_pe: torch.Tensor | None,
                        tok_k: torch.Tensor, tok_v: torch.Tensor, residual: torch.Tensor,
                        ) -> torch.Tensor:
        """``residual`` plus the attention of image tokens to the prompt tokens (B, N, C).

        ``img_q`` (nh, N, d), pre-projected and scaled, when the image side is shared;
        else ``keys_pe`` (B, N, C) with the query projection folded into the tokens.
        """
        nh = a.num_heads
        d = a.internal_dim // nh
        B, T, C = tok_k.shape
        kt = _heads(a.k_proj(tok_k), nh)                              # (B, nh, T, d)
        vt = _heads(a.v_proj(tok_v), nh)                              # (B, nh, T, d)
        if img_q is not None:
            # block-diagonal (B, nh*T, nh*d) @ (nh*d, N): logits laid out as (B, nh, T, N)
            eye = torch.eye(nh, device=kt.device, dtype=kt.dtype)
            kbd = torch.einsum("bhtd,hg->bhtgd", kt, eye).reshape(B, nh * T, nh * d)
            logits = torch.matmul(kbd, img_q.t()).view(B, nh, T, -1)
        else:
            wq = a.q_proj.weight.view(nh, d, C)
            m = torch.matmul(kt, wq) / math.sqrt(d)                   # (B, nh, T, C)
            c = (kt * a.q_proj.bias.view(nh, 1, d)).sum(-1) / math.sqrt(d)  # (B, nh, T)
            logits = torch.baddbmm(c.view(B, nh * T, 1), m.reshape(B, nh * T, C),
                                   keys_pe.transpose(1, 2)).view(B, nh, T, -1)
        attn = _softmax_tokens(logits).view(B, nh * T, -1).transpose(1, 2)  # (B, N, nh*T)
        wo = a.out_proj.weight.view(C, nh, d)                         # (C, nh, d)
        # each head's attention sums to 1 over its T tokens: the output bias, split
        # over the heads, rides along in the rank-(nh*T) update
        u = torch.einsum("bhtd,chd->bhtc", vt, wo) + a.out_proj.bias.view(1, 1, 1, C) / nh
        return torch.baddbmm(residual, attn, u.reshape(B, nh * T, C))

    @torch.inference_mode()
    def decode(self, ctx: DecoderContext, points: torch.Tensor,
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mask logits ``(B, 3, H_m, W_m)`` and predicted IoU ``(B, 3)`` for point
        prompts ``(B, 2)`` given in pixels of the encoder input (x, y)."""
        keys, hyper, iou = self.decode_tokens(ctx, points)
        return self.masks(keys, hyper, ctx.grid), iou

    @torch.inference_mode()
    def decode_tokens(self, ctx: DecoderContext, points: torch.Tensor,
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The two-way transformer's outputs for point prompts ``(B, 2)``: image tokens
        ``(B, N, 256)``, the three masks' hypernetwork outputs ``(B, 3, 32)`` and their
        predicted IoU ``(B, 3)``.  :meth:`masks` turns the first two into mask logits;
        the IoU needs no mask, so a caller can skip the prompts it would reject."""
        tr = self.tr
        blk0, blk1 = tr.layers
        tokens = self._tokens(ctx, points)                            # (B, 7, C)
        B = tokens.shape[0]
        # block 0: skip_first_layer_pe, image side shared
        q = blk0.norm1(blk0.self_attn(q=tokens, k=tokens, v=tokens))
        a = blk0.cross_attn_token_to_image
        nh, T = a.num_heads, tokens.shape[1]
        qh = _heads(a.q_proj(q + tokens), nh) / math.sqrt(a.internal_dim // nh)  # (B, nh, T, d)
        # the image keys are the same for every prompt: one product a head, the prompts'
        # queries stacked (B*T rows), not the keys repeated for each prompt
        qh = qh.transpose(0, 1).reshape(nh, B * T, -1)
        att = torch.softmax(torch.bmm(qh, ctx.k1.transpose(1, 2)), dim=-1)       # (nh, B*T, N)
        o = torch.bmm(att, ctx.v1).view(nh, B, T, -1).transpose(0, 1)           # (B, nh, T, d)
        q = blk0.norm2(q + a.out_proj(_merge_heads(o)))
        q = blk0.norm3(q + blk0.mlp(q))
        keys = blk0.norm4(self._image_to_token(blk0.cross_attn_image_to_token, ctx.q1, None,
                                               q + tokens, q, ctx.src.unsqueeze(0)))  # (B, N, C)
        # block 1
        qq = q + tokens
        q = blk1.norm1(q + blk1.self_attn(q=qq, k=qq, v=q))
        kpe = keys + ctx.pe
        q = blk1.norm2(q + self._token_to_image(blk1.cross_attn_token_to_image, q + tokens,
                                                kpe, keys))
        q = blk1.norm3(q + blk1.mlp(q))
        keys = blk1.norm4(self._image_to_token(blk1.cross_attn_image_to_token, None, kpe,
                                               q + tokens, q, keys))
        # final attention of the tokens to the image, for the tokens read after it: the
        # IoU token and mask tokens 1..3 (SAM's multimask outputs; each query attends alone)
        q, tokens = q[:, _READ_TOKENS], tokens[:, _READ_TOKENS]
        kpe = keys + ctx.pe
        q = tr.norm_final_attn(q + self._token_to_image(tr.final_attn_token_to_image,
                                                        q + tokens, kpe, keys))
        iou = self.dec.iou_prediction_head(q[:, 0])[:, 1:]
        hyper = torch.stack([self.dec.output_hypernetworks_mlps[i](q[:, i])
                             for i in (1, 2, 3)], dim=1)              # (B, 3, 32)
        return keys, hyper, iou

    @staticmethod
    def points_tensor(points: np.ndarray, device: torch.device) -> torch.Tensor:
        return torch.as_tensor(np.asarray(points, dtype=np.float32), device=device).reshape(-1, 2)
