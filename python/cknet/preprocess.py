"""The frame preprocessing of docs/FORMAT.md, bit for bit: gray, threshold, crop, area resize, u8."""

from dataclasses import dataclass
from functools import lru_cache
import math

import numpy as np

F32 = np.float32


def _round_half_away(x: float) -> int:
    return int(math.floor(x + 0.5)) if x >= 0 else -int(math.floor(-x + 0.5))


@lru_cache(maxsize=64)
def _area_taps(src: int, dst: int):
    """For each output cell, the (source index, weight) pairs it averages, in order. Cached: it is
    the same for every frame of a camera, and computing it was half of a frame's preprocessing."""
    scale = src / dst
    taps = []
    for o in range(dst):
        a, b = o * scale, (o + 1) * scale
        cell = []
        i = math.floor(a)
        while i < b and i < src:
            overlap = max(min(b, i + 1.0) - max(a, float(i)), 0.0)
            if overlap > 0.0:
                cell.append((i, F32(overlap / scale)))
            i += 1
        taps.append(tuple(cell))
    return tuple(taps)


@lru_cache(maxsize=64)
def _tap_table(src: int, dst: int):
    """[`_area_taps`] as two [dst, T] arrays (source index, weight), short cells padded with
    weight-0 taps of index 0."""
    taps = _area_taps(src, dst)
    width = max(len(c) for c in taps)
    index = np.zeros((dst, width), dtype=np.intp)
    weight = np.zeros((dst, width), dtype=F32)
    for o, cell in enumerate(taps):
        for t, (i, w) in enumerate(cell):
            index[o, t], weight[o, t] = i, w
    return index, weight


@dataclass
class Preprocess:
    threshold: float
    crop_top: float
    crop_bottom: float
    crop_left: float
    crop_right: float
    height: int
    width: int

    @classmethod
    def from_config(cls, p: dict) -> "Preprocess":
        c = p["crop"]
        return cls(p["threshold"], c["top"], c["bottom"], c["left"], c["right"], p["height"], p["width"])

    def apply(self, rgb: np.ndarray) -> np.ndarray:
        """An RGB frame [fh, fw, 3] u8 -> the model's [height, width] u8 plane."""
        fh, fw = rgb.shape[0], rgb.shape[1]
        row0 = min(_round_half_away(self.crop_top * fh), max(fh - 1, 0))
        row1 = min(max(_round_half_away(self.crop_bottom * fh), row0 + 1), fh)
        col0 = min(_round_half_away(self.crop_left * fw), max(fw - 1, 0))
        col1 = min(max(_round_half_away(self.crop_right * fw), col0 + 1), fw)
        px = rgb[row0:row1, col0:col1].astype(F32)
        # The Rust code's f32 order: ((0.299 r + 0.587 g) + 0.114 b) / 255.
        gray = (F32(0.299) * px[..., 0] + F32(0.587) * px[..., 1] + F32(0.114) * px[..., 2]) / F32(255.0)
        gray = np.where(gray > F32(self.threshold), F32(1.0), gray).astype(F32)
        ch, cw = gray.shape
        # Each output cell sums its taps in order, from zero: column by column as a padded table
        # of taps (a padding tap adds 0·x = +0, which changes no sum), one array op per tap.
        index, weight = _tap_table(cw, self.width)
        half = np.zeros((ch, self.width), dtype=F32)
        for t in range(index.shape[1]):
            half = half + gray[:, index[:, t]] * weight[:, t]
        index, weight = _tap_table(ch, self.height)
        out = np.zeros((self.height, self.width), dtype=F32)
        for t in range(index.shape[1]):
            out = out + half[index[:, t], :] * weight[:, t, None]
        t = np.clip(out, 0.0, 1.0).astype(F32) * F32(255.0)
        fl = np.floor(t)
        return np.where(t - fl >= 0.5, fl + 1, fl).astype(np.uint8)
