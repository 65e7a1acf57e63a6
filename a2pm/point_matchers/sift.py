"""SIFT (OpenCV) with Lowe's ratio test and a mutual nearest-neighbour check."""

from __future__ import annotations

import cv2
import numpy as np

from ..image_io import to_gray
from .base import Matches, PointMatcher

__all__ = ["SIFTMatcher"]


class SIFTMatcher(PointMatcher):
    name = "sift"
    default_conf = {
        "max_keypoints": 4096,  # choice: enough for 640 px images, as the other sparse matchers
        "ratio": 0.8,           # issue "Foundation": ratio test 0.8
        "mutual": True,         # issue "Foundation": mutual check
    }

    def extract(self, image: np.ndarray) -> dict:
        sift = cv2.SIFT_create(nfeatures=self.conf["max_keypoints"])
        kps, desc = sift.detectAndCompute(to_gray(image), None)
        pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
        return {"keypoints": pts,
                "descriptors": desc if desc is not None else np.zeros((0, 128), np.float32)}

    def match_features(self, feats0, feats1) -> Matches:
        pts0, d0 = np.asarray(feats0["keypoints"], np.float64), feats0["descriptors"]
        pts1, d1 = np.asarray(feats1["keypoints"], np.float64), feats1["descriptors"]
        if len(pts0) < 2 or len(pts1) < 2:
            return Matches.empty()
        bf = cv2.BFMatcher(cv2.NORM_L2)
        knn01 = bf.knnMatch(d0, d1, k=2)
        dist = np.array([[m[0].distance, m[1].distance] for m in knn01])
        nn01 = np.array([m[0].trainIdx for m in knn01])
        ratio = dist[:, 0] / np.maximum(dist[:, 1], 1e-12)
        keep = ratio < self.conf["ratio"]
        if self.conf["mutual"]:
            nn10 = np.array([m[0].trainIdx for m in bf.knnMatch(d1, d0, k=1)])
            keep &= nn10[nn01] == np.arange(len(nn01))
        idx0 = np.nonzero(keep)[0]
        return Matches(pts0[idx0], pts1[nn01[idx0]], 1.0 - ratio[idx0])
