"""PCD files (PCL's Point Cloud Data format v0.7) of the accumulated map: written by the node's `map_save`
service, `pcd_save.*` and the replay's `--save-map`, read by PCL, Open3D and CloudCompare.

Written binary, fields x y z intensity as float32 (16 bytes a point), WIDTH = POINTS, HEIGHT 1, the identity
viewpoint. The frame of the points (the odometry frame) goes into a comment line `# frame_id <frame>`: PCD has
no frame field and every reader skips lines starting with '#'.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import numpy as np

FIELDS = ("x", "y", "z", "intensity")
DTYPE = np.dtype([(f, "<f4") for f in FIELDS])


def pcd_bytes(points: np.ndarray, intensity: Optional[np.ndarray] = None, frame_id: str = "") -> bytes:
    """A binary PCD file of (N, 3) points and (N,) intensity (zeros when None) as bytes."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = pts.shape[0]
    arr = np.zeros(n, dtype=DTYPE)
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if intensity is not None:
        inten = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if inten.shape[0] != n:
            raise ValueError(f"intensity has {inten.shape[0]} values for {n} points")
        arr["intensity"] = inten
    header = ["# .PCD v0.7 - Point Cloud Data file format"]
    if frame_id:
        header.append(f"# frame_id {frame_id}")
    header += ["VERSION 0.7", "FIELDS " + " ".join(FIELDS), "SIZE 4 4 4 4", "TYPE F F F F", "COUNT 1 1 1 1",
               f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}", "DATA binary"]
    return ("\n".join(header) + "\n").encode("ascii") + arr.tobytes()


def write_pcd(path, points: np.ndarray, intensity: Optional[np.ndarray] = None, frame_id: str = "") -> Path:
    """Write `pcd_bytes(...)` to `path` (parent directories created; written to a temporary file first and
    renamed, so a reader never sees half a file). Returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_bytes(pcd_bytes(points, intensity, frame_id))
    os.replace(tmp, p)
    return p
