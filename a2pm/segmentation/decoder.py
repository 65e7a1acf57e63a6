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
- The first transposed convolution of the masks never multiplies a prompt's
  ``(N, 256)`` image tokens: they are two LayerNorms of the shared image tokens
  plus two rank-56 updates, so their product with the convolution is the image's
  own product (once per image), row-scaled, plus a rank-115 product per prompt
  (:class:`PromptTokens`; 1.1 instead of 2.5 GFLOP a batch of 16 prompts at 640x480).
- Masks can be decoded at a coarser stride than the stock 4 px of the encoder
  input: the last (stride 8) or both (stride 16) 2x2 transposed convolutions are
  then applied with their kernels averaged over the skipped sub-pixels.  (Pooling
  the image tokens instead, 2x2, was measured to lose most boxes at 640x480.)

Inputs are point prompts (one positive point each); outputs are the three
multimask logits and their predicted IoU, as with ``multimask_output=True``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["FastMaskDecoder", "DecoderContext", "PromptTokens"]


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
    up: torch.Tensor | None = None  # (N, K) the image tokens' part of the masks' first layer


@dataclass(frozen=True)
class PromptTokens:
    """A batch of prompts' image tokens after the two-way transformer, as factors.

    Block ``i`` (0, 1) adds the rank-56 update ``attn_i @ update_i`` to its input
    and normalises the sum (LayerNorm: ``mean_i``, ``rstd_i`` per token); block 0's
    input is the image's tokens, shared.  :meth:`FastMaskDecoder.masks` needs no
    more; index it (``tokens[rows]``) to keep some prompts.
    """

    attn0: torch.Tensor     # (B, N, 56)
    update0: torch.Tensor   # (B, 56, C)
    mean0: torch.Tensor     # (B, N, 1)
    rstd0: torch.Tensor     # (B, N, 1)
    attn1: torch.Tensor
    update1: torch.Tensor
    mean1: torch.Tensor
    rstd1: torch.Tensor
    up: torch.Tensor        # DecoderContext.up, shared

    def __len__(self) -> int:
        return self.attn0.shape[0]

    def __getitem__(self, rows) -> "PromptTokens":
        return PromptTokens(**{f.name: getattr(self, f.name)[rows] for f in fields(self)
                               if f.name != "up"}, up=self.up)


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
        with torch.no_grad():
            self._upscale = self._build_upscale(factor)
            self._folded = self._fold_norms()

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

    def _fold_norms(self) -> dict:
        """The masks' first layer with the scales and shifts of the two blocks' last
        LayerNorms folded in (see :meth:`_first_layer`)."""
        n0, n1 = self.tr.layers[0].norm4, self.tr.layers[1].norm4
        w = n1.weight[:, None] * self._upscale["w1"]                       # (C, K)
        return {"w": w, "w_src": n0.weight[:, None] * w,
                "rows": torch.stack([n0.weight @ w, n0.bias @ w, w.sum(0)]),  # (3, K)
                "bias": n1.bias @ self._upscale["w1"] + self._upscale["b1"]}

    def _first_layer(self, t: PromptTokens) -> torch.Tensor:
        """``keys @ w1 + b1`` (B*N, K) of the first transposed convolution, from factors.

        ``keys = r1 (x1 - m1) g1 + b1`` with ``x1 = keys0 + A1 U1`` and ``keys0 = r0 (x0 - m0)
        g0 + b0``, ``x0 = src + A0 U0``; so ``keys @ w1`` is ``r0 r1 (src g0 g1 w1)`` (the
        image's, :meth:`prepare`) plus one rank-115 product: ``[r0 r1 A0, r1 A1, -r0 r1 m0,
        r1, -r1 m1] @ [U0 g0 g1 w1, U1 g1 w1, g0 g1 w1, b0 g1 w1, 1 g1 w1]``.
        """
        f = self._folded
        r1 = t.rstd1
        r01 = r1 * t.rstd0
        left = torch.cat([t.attn0 * r01, t.attn1 * r1, -r01 * t.mean0, r1, -r1 * t.mean1], dim=2)
        right = torch.cat([torch.matmul(t.update0, f["w_src"]), torch.matmul(t.update1, f["w"]),
                           f["rows"].expand(len(t), -1, -1)], dim=1)
        y = torch.baddbmm(f["bias"], left, right).addcmul_(r01, t.up)        # (B, N, K)
        return y.view(-1, y.shape[-1])

    def masks(self, tokens: PromptTokens | torch.Tensor, hyper: torch.Tensor,
              grid: tuple[int, int]) -> torch.Tensor:
        """Mask logits (B, 3, h*s, w*s) from the prompts' image tokens (:class:`PromptTokens`,
        or a ``(B, N, 256)`` tensor) and hypernetwork outputs (B, 3, 32) of
        :meth:`decode_tokens` (any subset of its prompts); s = 4, 2 or 1 cells per token
        for stride 4, 8, 16."""
        u = self._upscale
        s1, s2 = u["s1"], u["s2"]
        if isinstance(tokens, PromptTokens):
            B, N = tokens.attn0.shape[:2]
            y = self._first_layer(tokens)                                   # (BN, s1*s1*64)
        else:
            B, N, _ = tokens.shape
            y = torch.addmm(u["b1"], tokens.reshape(B * N, -1), u["w1"])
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
        src = src.contiguous()
        return DecoderContext(src=src, pe=pe.contiguous(), k1=k1.contiguous(),
                              v1=v1.contiguous(), q1=_merge_heads(q1).contiguous(), grid=(h, w),
                              input_side=float(input_side), up=src @ self._folded["w_src"])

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
                        tok_k: torch.Tensor, tok_v: torch.Tensor,
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """The attention of image tokens to the prompt tokens as a rank-(heads*T) update
        ``attn @ update``, ``(B, N, heads*T)`` by ``(B, heads*T, C)``.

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
        return attn, u.reshape(B, nh * T, C)

    @staticmethod
    def _norm(ln: torch.nn.LayerNorm, x: torch.Tensor, stats: bool):
        """``ln(x)``, with its per-token mean and 1/std (None unless ``stats``)."""
        if not stats:
            return ln(x), None, None
        return torch.native_layer_norm(x, ln.normalized_shape, ln.weight, ln.bias, ln.eps)

    @torch.inference_mode()
    def decode(self, ctx: DecoderContext, points: torch.Tensor,
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mask logits ``(B, 3, H_m, W_m)`` and predicted IoU ``(B, 3)`` for point
        prompts ``(B, 2)`` given in pixels of the encoder input (x, y)."""
        keys, hyper, iou = self.decode_tokens(ctx, points)
        return self.masks(keys, hyper, ctx.grid), iou

    @torch.inference_mode()
    def decode_tokens(self, ctx: DecoderContext, points: torch.Tensor, dense: bool = False,
                      ) -> tuple[PromptTokens | torch.Tensor, torch.Tensor, torch.Tensor]:
        """The two-way transformer's outputs for point prompts ``(B, 2)``: the image
        tokens (:class:`PromptTokens`, or with ``dense`` a ``(B, N, 256)`` tensor), the
        three masks' hypernetwork outputs ``(B, 3, 32)`` and their predicted IoU ``(B, 3)``.
        :meth:`masks` turns the first two into mask logits; the IoU needs no mask, so a
        caller can skip the prompts it would reject."""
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
        attn0, update0 = self._image_to_token(blk0.cross_attn_image_to_token, ctx.q1, None,
                                              q + tokens, q)
        keys, mean0, rstd0 = self._norm(blk0.norm4, torch.baddbmm(ctx.src.unsqueeze(0), attn0,
                                                                  update0), not dense)  # (B, N, C)
        # block 1
        qq = q + tokens
        q = blk1.norm1(q + blk1.self_attn(q=qq, k=qq, v=q))
        kpe = keys + ctx.pe
        q = blk1.norm2(q + self._token_to_image(blk1.cross_attn_token_to_image, q + tokens,
                                                kpe, keys))
        q = blk1.norm3(q + blk1.mlp(q))
        attn1, update1 = self._image_to_token(blk1.cross_attn_image_to_token, None, kpe,
                                              q + tokens, q)
        del kpe
        keys, mean1, rstd1 = self._norm(blk1.norm4, torch.baddbmm(keys, attn1, update1), not dense)
        # final attention of the tokens to the image, for the tokens read after it: the
        # IoU token and mask tokens 1..3 (SAM's multimask outputs; each query attends alone)
        q, tokens = q[:, _READ_TOKENS], tokens[:, _READ_TOKENS]
        kpe = keys + ctx.pe
        q = tr.norm_final_attn(q + self._token_to_image(tr.final_attn_token_to_image,
                                                        q + tokens, kpe, keys))
        iou = self.dec.iou_prediction_head(q[:, 0])[:, 1:]
        hyper = torch.stack([self.dec.output_hypernetworks_mlps[i](q[:, i])
                             for i in (1, 2, 3)], dim=1)              # (B, 3, 32)
        if dense:
            return keys, hyper, iou
        return PromptTokens(attn0, update0, mean0, rstd0, attn1, update1, mean1, rstd1,
                            ctx.up), hyper, iou

    @staticmethod
    def points_tensor(points: np.ndarray, device: torch.device) -> torch.Tensor:
        return torch.as_tensor(np.asarray(points, dtype=np.float32), device=device).reshape(-1, 2)
