"""SAM (segment-anything ViT-B/L/H) from a checkpoint file the user names.

No SAM weights ship in a package: ``checkpoint`` is required.  ``variant`` "auto"
reads the ViT size off the checkpoint; naming one ("vit_b", "vit_l", "vit_h")
also checks that the file is that model.  The ViT encoder needs SAM's stock
geometry (1024x1024 input), and the settings default to the paper's (32x32 grid,
SAM's thresholds); the boxes come from the same area generator as MobileSAM's.
"""

from __future__ import annotations

from typing import Any, ClassVar, Mapping

import torch

from ..errors import ConfigError, ModelError
from .models import SAM_VARIANTS, checkpoint_version, load_sam
from .point_grid import GRID_CONF, PointGridSegmenter

__all__ = ["SamSegmenter"]


class SamSegmenter(PointGridSegmenter):
    name = "sam"
    default_conf: ClassVar[Mapping[str, Any]] = {
        **GRID_CONF,
        "variant": "auto",        # choice: read the ViT size off the checkpoint
        "points_per_side": 32,    # paper: SAM ViT-H with a 32x32 point grid
        "points_per_batch": 64,   # SAM automatic mask generator default
    }
    presets: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        "quality": {},
        "fast": {"points_per_side": 16, "mask_stride": 8},
    }

    def _check_conf(self, conf: Mapping[str, Any]) -> None:
        super()._check_conf(conf)
        if conf["variant"] not in SAM_VARIANTS:
            raise ConfigError(f"unknown SAM variant {conf['variant']!r}; allowed: "
                              f"{', '.join(SAM_VARIANTS)}", field="variant")
        if not conf["checkpoint"]:
            raise ModelError("the sam segmenter needs a checkpoint file: set 'checkpoint' to a "
                             "segment-anything ViT checkpoint (e.g. sam_vit_b_01ec64.pth)")

    @property
    def model_version(self) -> str:
        return checkpoint_version(self.conf["variant"], self.conf["checkpoint"])

    def _load(self) -> torch.nn.Module:
        return load_sam(self.conf["variant"], self.conf["checkpoint"], self.device)
