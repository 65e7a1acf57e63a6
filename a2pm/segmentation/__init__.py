"""Segmentation: candidate areas (boxes) of an image from a SAM-family model.

``get_segmenter(name="mobilesam", conf=None, device="auto").segment(image)``
returns a :class:`Segmentation` (boxes in pixels of the original image, scores,
image size).  MobileSAM is the default and ships its weights; SAM and SAM2 load a
checkpoint file the user names.
"""

from .base import Segmentation, Segmenter
from .boxes import box_iou, box_nms, box_recall, component_boxes
from .mobilesam import MobileSamSegmenter
from .registry import SEGMENTERS, get_segmenter
from .sam import SamSegmenter
from .sam2 import Sam2Segmenter

__all__ = ["Segmentation", "Segmenter", "get_segmenter", "SEGMENTERS", "MobileSamSegmenter",
           "SamSegmenter", "Sam2Segmenter", "component_boxes", "box_iou", "box_nms",
           "box_recall"]
