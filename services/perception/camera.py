"""Camera preprocessing: temporal smoothing, CLAHE, classical ROI detector (OpenCV).

Pure logic. The detector looks for blobs that differ from the sea in the band between the
horizon and the bow, and returns each blob's bearing (rad, + to port, as the heading
convention) and apparent angular width. The encoder gets the smoothed, CLAHE'd frame; the
detector runs on the newest frame after CLAHE (smoothing at 2 s steps smears moving objects).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from services.perception.config import CameraConfig


@dataclass
class CameraResult:
    image_HW3: np.ndarray
    """Smoothed + CLAHE'd uint8 frame for the vision encoder."""
    detections_D3: np.ndarray
    """Rows of (bearing rad, angular width rad, bottom row fraction 0..1)."""


class CameraPreprocessor:
    """Keeps the last few frames of one vessel's camera."""

    def __init__(self, cfg: CameraConfig | None = None) -> None:
        # OpenCV's worker pool off, for the whole process: on a 64×64 frame handing work to a second
        # thread costs more than it saves, and that thread contends with the other vessels' processes
        # for the same two cores (4 vessels in real time: perception 0.17 instead of 0.22 cores).
        cv2.setNumThreads(1)
        self.cfg = cfg = cfg or CameraConfig()
        self.frames: deque[np.ndarray] = deque(maxlen=cfg.smooth_frames)
        self.clahe = cv2.createCLAHE(clipLimit=cfg.clahe_clip, tileGridSize=(cfg.clahe_tiles, cfg.clahe_tiles))
        self.last: CameraResult | None = None

    def reset(self) -> None:
        self.frames.clear()
        self.last = None

    def _clahe(self, img: np.ndarray) -> np.ndarray:
        lab = cv2.cvtColor(img, cv2.COLOR_RGB2LAB)
        lab[:, :, 0] = self.clahe.apply(lab[:, :, 0])
        return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)

    def process(self, image_HW3: np.ndarray, fresh: bool = True, for_encoder: bool = True) -> CameraResult:
        """Add a frame (when fresh) and return the encoder image and detections. `for_encoder=False` (no vision
        net reads it): the detections alone; the image returned is the frame as it came."""
        img = np.ascontiguousarray(image_HW3, np.uint8)
        if not fresh and self.last is not None:
            return self.last
        if not for_encoder:
            self.last = CameraResult(image_HW3=img, detections_D3=detect_objects(self._clahe(img), self.cfg))
            return self.last
        self.frames.append(img.astype(np.float32))
        w = np.array([0.5**i for i in range(len(self.frames))][::-1], np.float32)
        smooth = np.tensordot(w / w.sum(), np.stack(self.frames), axes=1)
        enc = self._clahe(np.clip(smooth + 0.5, 0, 255).astype(np.uint8))
        det = detect_objects(self._clahe(img), self.cfg)
        self.last = CameraResult(image_HW3=enc, detections_D3=det)
        return self.last


def detect_objects(image_HW3: np.ndarray, cfg: CameraConfig | None = None) -> np.ndarray:
    """Blobs that stand out from the sea: (bearing, angular width, bottom row fraction) per blob."""
    cfg = cfg or CameraConfig()
    h, w = image_HW3.shape[:2]
    r0, r1 = int(cfg.horizon_band[0] * h), int(cfg.horizon_band[1] * h)
    rows = np.ascontiguousarray(image_HW3[r0:r1])  # per-pixel conversions: only the band is needed
    band = cv2.cvtColor(rows, cv2.COLOR_RGB2GRAY).astype(np.float32)
    sea = np.median(band, axis=1, keepdims=True)
    hsv = cv2.cvtColor(rows, cv2.COLOR_RGB2HSV).astype(np.float32)
    sat_sea = np.median(hsv[:, :, 1], axis=1, keepdims=True)
    diff = np.maximum(np.abs(band - sea), 0.5 * np.abs(hsv[:, :, 1] - sat_sea))
    mask = (diff > cfg.diff_thresh).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    n, _, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    for i in range(1, n):
        x, y, bw, bh, area = stats[i]
        if area < cfg.min_area_px:
            continue
        cx = cents[i][0] + 0.5
        bearing = (0.5 - cx / w) * cfg.fov_rad
        out.append((bearing, bw / w * cfg.fov_rad, (r0 + y + bh) / h))
    return np.asarray(out, np.float64).reshape(-1, 3)
