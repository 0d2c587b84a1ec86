"""Instance segmentation behind one small contract, for Set-of-Mark annotation.

Two implementations: :class:`SimSegmenter` reads the simulator's exact instance segmentation
(the default in simulation) and :class:`Sam2Segmenter` runs SAM 2's automatic mask generator on
the RGB image, with weights from a local file (optional extra ``qdp[sam2]``, imported lazily).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class Segment:
    """One instance mask.

    Attributes:
        mask: ``(H, W)`` bool.
        label: the source's instance label when it has one (simulator: ``1 + i`` part ``i``,
            ``1 + P`` the robot); ``None`` for a segmenter that only sees pixels (SAM 2).
            Planning never reads it; it only grounds a mark to a simulator part id.
        score: the segmenter's confidence in ``[0, 1]``.
    """

    mask: np.ndarray
    label: int | None = None
    score: float = 1.0

    @property
    def area(self) -> int:
        return int(self.mask.sum())


@runtime_checkable
class Segmenter(Protocol):
    """``segment(rgb, segmentation=None) -> list[Segment]``.

    ``rgb`` is ``(H, W, 3)`` uint8; ``segmentation`` the simulator's ``(H, W)`` int labels when
    available (segmenters that work from pixels ignore it).
    """

    def segment(self, rgb: np.ndarray, segmentation: np.ndarray | None = None) -> list[Segment]: ...


class SimSegmenter:
    """Masks from the simulator's instance segmentation (exact).

    Args:
        min_area: masks smaller than this many pixels are dropped (a part almost hidden).
        include_background: keep label 0 as a segment (never wanted for marks; for tests).
    """

    def __init__(self, min_area: int = 40, include_background: bool = False):
        if min_area < 1:
            raise ValueError(f"min_area must be at least 1 pixel, got {min_area}")
        self.min_area = int(min_area)
        self.include_background = include_background

    def segment(self, rgb: np.ndarray, segmentation: np.ndarray | None = None) -> list[Segment]:
        if segmentation is None:
            raise ValueError(
                "SimSegmenter needs the simulator's segmentation image: render the camera with "
                "segmentation=True (env.render_camera(name)) or use Sam2Segmenter on RGB alone"
            )
        seg = np.asarray(segmentation)
        if seg.ndim != 2 or (rgb is not None and seg.shape != np.asarray(rgb).shape[:2]):
            raise ValueError(f"segmentation must be (H, W) matching the image, got {seg.shape}")
        out = []
        for lab in np.unique(seg):
            if lab == 0 and not self.include_background:
                continue
            m = seg == lab
            if m.sum() >= self.min_area:
                out.append(Segment(m, int(lab), 1.0))
        return out


class Sam2Segmenter:
    """SAM 2's automatic mask generator on the RGB image.

    Needs the optional extra (``pip install 'qdp[sam2]'``, which installs Meta's ``sam2``
    package) and a checkpoint on local disk; nothing is downloaded.

    Args:
        checkpoint: path of the weights, e.g. ``~/models/sam2.1_hiera_small.pt``.
        config: SAM 2 model config name or path, e.g. ``configs/sam2.1/sam2.1_hiera_s.yaml``.
        device: torch device string.
        min_area: masks smaller than this many pixels are dropped.
        max_area_fraction: masks covering more of the image than this (the floor) are dropped.
        points_per_side: density of the generator's point grid.
    """

    def __init__(self, checkpoint: str | Path, config: str, device: str = "cpu", min_area: int = 40,
                 max_area_fraction: float = 0.3, points_per_side: int = 32):
        try:
            from sam2.automatic_mask_generator import SAM2AutomaticMaskGenerator
            from sam2.build_sam import build_sam2
        except ImportError as e:
            raise RuntimeError(
                "SAM 2 is not installed: install the optional extra with `pip install 'qdp[sam2]'` "
                f"(Meta's `sam2` package), or use the simulator's segmentation (SimSegmenter). ({e})"
            ) from None
        ckpt = Path(checkpoint).expanduser()
        if not ckpt.is_file():
            raise FileNotFoundError(
                f"SAM 2 checkpoint not found at {ckpt}: download a SAM 2 checkpoint (e.g. "
                "sam2.1_hiera_small.pt) to local disk yourself and pass its path; qdp never downloads weights"
            )
        self.min_area, self.max_area_fraction = int(min_area), float(max_area_fraction)
        model = build_sam2(config, str(ckpt), device=device)
        self._gen = SAM2AutomaticMaskGenerator(model, points_per_side=points_per_side)

    def segment(self, rgb: np.ndarray, segmentation: np.ndarray | None = None) -> list[Segment]:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        limit = self.max_area_fraction * rgb.shape[0] * rgb.shape[1]
        out = []
        for m in self._gen.generate(rgb):
            mask = np.asarray(m["segmentation"], dtype=bool)
            if self.min_area <= mask.sum() <= limit:
                out.append(Segment(mask, None, float(m.get("predicted_iou", 1.0))))
        return out
