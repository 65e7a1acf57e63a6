"""MobileSAM's encoder and our mask decoder's transformer run by ONNX Runtime on the CPU.

Measured on 2 vCPUs (issue 13), a 640x480 image, with :mod:`a2pm.allocator`'s
settings (8 dev images, the same boxes): the encoder 0.28 s against torch's 0.34 s on
2 threads (0.42 / 0.50 s on 1, the thread count of each image when a pair's two run
at once); the decoder 2.29 s against torch's 1.71 s (3.09 / 2.57 s on 1).  So the CPU
preset runs ``onnx_encoder``: this module's encoder, torch's decoder.  (Before the
allocator's settings torch's decoder page-faulted and ONNX Runtime's was the faster.)
tests/a2pm/test_segmentation_onnx.py holds the outputs to a stated tolerance.

The graphs are not shipped: at first use each one is exported from the weights
the package installed (torch's TorchScript exporter, about 13 s) into
:func:`onnx_dir`, named by a digest of everything baked into it (weights,
input shape, decoder batch and mask stride, torch and exporter versions), written
to a temporary file and renamed into place, so concurrent workers never read half
a graph.  When the cache directory cannot be written the graph is kept in memory.

Sessions are made per intra-op thread count and take the calling thread's torch
count (:mod:`a2pm.parallel` runs two images on one thread each), so one graph
serves both.  Inputs of another shape (another ``size``) export their own graph.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import logging
import os
import threading
import warnings
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..atomic import write_bytes_atomic
from ..errors import ConfigError
from .decoder import DecoderContext, FastMaskDecoder
from .encoder import encode_tinyvit

__all__ = ["OnnxGraph", "OnnxEncoder", "OnnxDecoder", "onnx_dir"]

logger = logging.getLogger(__name__)

EXPORT_VERSION = "3"  # bump when the exported graphs change for the same inputs
OPSET = 18


def onnx_dir() -> Path:
    """``$A2PM_ONNX_DIR``, else ``$XDG_CACHE_HOME/a2pm-onnx``, else ``~/.cache/a2pm-onnx``.

    Apart from the result cache (``A2PM_CACHE_DIR``): a graph depends on the weights
    and the software only, so one export serves every cache, service and test run.
    """
    env = os.environ.get("A2PM_ONNX_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "a2pm-onnx"


def _ort():
    try:
        import onnxruntime
    except ImportError as exc:  # pinned in requirements.lock: only a hand-made install lacks it
        raise ConfigError("runtime 'onnx' needs the onnxruntime package (pip install onnxruntime); "
                          "or set runtime 'torch'", field="runtime") from exc
    return onnxruntime


class OnnxGraph:
    """One exported graph: exported (or found in ``directory``) on first use, then run
    by a CPU session per thread count."""

    def __init__(self, name: str, key: str, export: Callable[[io.BytesIO], None],
                 inputs: Sequence[str], directory: Path | None = None):
        self.name = name
        self.key = key
        self._export = export
        self.inputs = tuple(inputs)
        self.directory = Path(directory) if directory is not None else onnx_dir()
        self._model: bytes | str | None = None
        self._sessions: dict[int, object] = {}
        self._lock = threading.Lock()
        self.exported = False  # True once this process exported the graph itself

    @property
    def path(self) -> Path:
        digest = hashlib.sha256(self.key.encode()).hexdigest()[:16]
        return self.directory / f"{self.name}-{digest}.onnx"

    def _load(self) -> bytes | str:
        path = self.path
        if path.is_file():
            return str(path)
        try:  # one exporter a machine: other processes wait for its file
            path.parent.mkdir(parents=True, exist_ok=True)
            lock = open(path.with_suffix(".lock"), "a")
        except OSError:
            return self._export_and_store(path)
        with lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if path.is_file():
                return str(path)
            return self._export_and_store(path)

    def _export_and_store(self, path: Path) -> bytes | str:
        buf = io.BytesIO()
        self._export(buf)
        self.exported = True
        data = buf.getvalue()
        try:
            # 0644: a temporary file's 0600 would hide it from other users' workers
            write_bytes_atomic(path, data, mode=0o644)
            logger.info("exported %s to %s (%d bytes)", self.name, path, len(data))
        except OSError as exc:
            logger.warning("cannot store %s in %s (%s); keeping it in memory", self.name,
                           path.parent, exc)
            return data
        return str(path)

    def session(self):
        threads = max(1, torch.get_num_threads())
        sess = self._sessions.get(threads)
        if sess is not None:
            return sess
        with self._lock:
            if self._model is None:
                self._model = self._load()
            sess = self._sessions.get(threads)
            if sess is None:
                ort = _ort()
                so = ort.SessionOptions()
                so.intra_op_num_threads = threads
                so.inter_op_num_threads = 1
                so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
                try:
                    sess = ort.InferenceSession(self._model, so, providers=["CPUExecutionProvider"])
                except Exception as exc:  # noqa: BLE001 - ORT's own error types: a damaged file
                    if not isinstance(self._model, str):
                        raise
                    logger.warning("cannot load %s (%s); exporting it again", self._model, exc)
                    Path(self._model).unlink(missing_ok=True)
                    self._model = self._export_and_store(self.path)
                    sess = ort.InferenceSession(self._model, so, providers=["CPUExecutionProvider"])
                self._sessions[threads] = sess
        return sess

    def run(self, *arrays: np.ndarray) -> list[np.ndarray]:
        feed = {n: np.ascontiguousarray(a, dtype=np.float32) for n, a in zip(self.inputs, arrays)}
        return self.session().run(None, feed)


def _export_to(module: torch.nn.Module, args: tuple, inputs: Sequence[str],
               outputs: Sequence[str]) -> Callable[[io.BytesIO], None]:
    def export(buf: io.BytesIO) -> None:
        with torch.no_grad(), warnings.catch_warnings():
            # the tracer warns of every Python branch on a shape: shapes are fixed per graph
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            # deprecated, still in torch 2.14; the dynamo exporter works too but also needs
            # onnxscript and exported slower here (both graphs 58 s against 44 s, loaded machine)
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(module, args, buf, dynamo=False, opset_version=OPSET,
                              input_names=list(inputs), output_names=list(outputs))
    return export


class _Encode(torch.nn.Module):
    def __init__(self, encoder: torch.nn.Module):
        super().__init__()
        self.encoder = encoder

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return encode_tinyvit(self.encoder, x)


class _Graphs:
    """The graphs of one model, one per ``spec`` (the shapes and settings baked in)."""

    def __init__(self, name: str, weights_version: str, directory: Path | None):
        self.name = name
        self.weights_version = weights_version
        self.directory = directory
        self.by_spec: dict[tuple, OnnxGraph] = {}
        self._lock = threading.Lock()

    def get(self, spec: tuple, module: Callable[[], torch.nn.Module], example: Callable[[], tuple],
            inputs: Sequence[str], outputs: Sequence[str]) -> OnnxGraph:
        with self._lock:
            g = self.by_spec.get(spec)
            if g is None:
                key = "|".join(map(str, (self.name, EXPORT_VERSION, self.weights_version, spec,
                                         torch.__version__, OPSET)))
                g = OnnxGraph(self.name, key, _export_to(module(), example(), inputs, outputs),
                              inputs, self.directory)
                self.by_spec[spec] = g
        return g

    def values(self):
        return self.by_spec.values()


class OnnxEncoder:
    """``encode(x)`` of :class:`~a2pm.segmentation.generator.AreaGenerator` for TinyViT:
    a graph per input shape."""

    def __init__(self, encoder: torch.nn.Module, weights_version: str,
                 directory: Path | None = None):
        self.module = _Encode(encoder).eval()
        self.graphs = _Graphs("tinyvit", weights_version, directory)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        shape = tuple(x.shape)
        graph = self.graphs.get(shape, lambda: self.module, lambda: (torch.zeros(shape),),
                                ["x"], ["embedding"])
        (emb,) = graph.run(x.detach().cpu().numpy())
        return torch.from_numpy(emb)


class _Decode(torch.nn.Module):
    def __init__(self, decoder: FastMaskDecoder, grid: tuple[int, int], input_side: float):
        super().__init__()
        self.decoder = decoder
        self.grid = grid
        self.input_side = input_side

    def forward(self, src, pe, k1, v1, q1, points):
        ctx = DecoderContext(src=src, pe=pe, k1=k1, v1=v1, q1=q1, grid=self.grid,
                             input_side=self.input_side)
        return self.decoder.decode_tokens(ctx, points, dense=True)


_CTX = ("src", "pe", "k1", "v1", "q1")


class OnnxDecoder:
    """:class:`FastMaskDecoder`'s ``prepare`` (torch, once an image), ``decode_tokens``
    (ONNX, a graph per token grid at a fixed batch; a shorter batch is padded) and
    ``masks`` (torch: it runs on the prompts the IoU gate passes, a varying batch)."""

    def __init__(self, decoder: FastMaskDecoder, batch: int, weights_version: str,
                 directory: Path | None = None):
        self.decoder = decoder
        self.batch = int(batch)
        self.graphs = _Graphs("fast_mask_decoder", weights_version, directory)
        self.prepare = decoder.prepare
        self.masks = decoder.masks
        self.points_tensor = decoder.points_tensor

    def graph(self, ctx: DecoderContext) -> OnnxGraph:
        spec = (ctx.grid, ctx.input_side, self.batch)
        return self.graphs.get(
            spec, lambda: _Decode(self.decoder, ctx.grid, ctx.input_side),
            lambda: (*(getattr(ctx, n) for n in _CTX), torch.zeros(self.batch, 2)),
            [*_CTX, "points"], ["keys", "hyper", "iou"])

    def decode_tokens(self, ctx: DecoderContext, points: torch.Tensor,
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        graph = self.graph(ctx)
        ctx_arrays = [getattr(ctx, n).numpy() for n in _CTX]
        pts = points.detach().cpu().numpy().astype(np.float32).reshape(-1, 2)
        parts = []
        for start in range(0, len(pts), self.batch):
            chunk = pts[start:start + self.batch]
            n = len(chunk)
            if n < self.batch:  # pad with copies of the first point; their outputs are dropped
                chunk = np.concatenate([chunk, np.repeat(chunk[:1], self.batch - n, axis=0)])
            parts.append([a[:n] for a in graph.run(*ctx_arrays, chunk)])
        return tuple(torch.from_numpy(np.concatenate(a)) for a in zip(*parts))

    def decode(self, ctx: DecoderContext, points: torch.Tensor,
               ) -> tuple[torch.Tensor, torch.Tensor]:
        keys, hyper, iou = self.decode_tokens(ctx, points)
        return self.masks(keys, hyper, ctx.grid), iou


def main() -> None:
    """``python -m a2pm.segmentation.onnx_runtime``: export the CPU preset's graphs now
    (a Docker build step, so that no container pays the export at its first request)."""
    from . import get_segmenter

    seg = get_segmenter("mobilesam", device="cpu")
    if seg.conf["runtime"] == "torch":
        print("the CPU preset does not run ONNX: nothing to export")
        return
    rng = np.random.default_rng(0)
    w, h = seg.conf["size"]
    seg.segment(rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    gen = seg.generator()
    graphs = [*gen.encode.graphs.values()]
    if isinstance(gen.decoder, OnnxDecoder):
        graphs += gen.decoder.graphs.values()
    for g in graphs:
        print(g.path, "exported" if g.exported else "found")


if __name__ == "__main__":
    main()
