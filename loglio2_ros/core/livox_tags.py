"""Livox point tags as the driver documents them, and the filter that drops the points they flag as noise.

Input filtering of the pre-processing stage (paper §VI-A) for Livox clouds: each point's tag byte holds
bits 0-1 the noise confidence from its spatial position (00 normal, 01 high, 10 moderate, 11 low), bits
2-3 the noise confidence from its intensity (dust, rain, fog), bits 4-5 the return number.
"""
import numpy as np

from .config import TAG_FILTERS
TAG_SPATIAL_NOISE = 0x03    # bits 0-1
TAG_INTENSITY_NOISE = 0x0C  # bits 2-3
TAG_RETURN = 0x30           # bits 4-5: 00 return 0, 01 return 1, 10 return 2


def tag_keep(tag, mode="noise"):
    """Boolean keep-mask of the points of one cloud from their tags.

    mode "noise": drop every point the driver flags as noise (spatial or intensity, any confidence);
    "fastlio": keep returns 0 and 1 only, noise flags ignored (FAST-LIO's Livox handler);
    "none": keep everything.
    """
    t = np.asarray(tag).astype(np.uint8, copy=False)
    if mode == "noise":
        return (t & (TAG_SPATIAL_NOISE | TAG_INTENSITY_NOISE)) == 0
    if mode == "fastlio":
        ret = t & TAG_RETURN
        return (ret == 0x00) | (ret == 0x10)
    if mode == "none":
        return np.ones(t.shape, bool)
    raise ValueError(f"livox_tag_filter must be one of {', '.join(TAG_FILTERS)}, got {mode!r}")
