"""Recipe section ``[record]``: what goes into Rerun recordings."""

from __future__ import annotations

from dataclasses import dataclass

from workbench.config import spec


@dataclass
class RecordConfig:
    path: str = spec("", help="write a .rrd here ('' = no recording)")
    jpeg_quality: int = spec(85, ge=10, le=100, help="RGB images are JPEG-compressed")
    depth: bool = spec(True, help="log depth images")
    masks: bool = spec(False, help="log segmentation masks (evaluation only)")
    every: int = spec(1, ge=1, help="log camera images every k-th frame")
