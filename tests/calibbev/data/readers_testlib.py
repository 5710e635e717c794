"""Small writers for the reader tests: images, PCD files (any field set, the three DATA modes) and .npz clouds, so the
broken-file tests build their folders in tmp_path without the real data."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

from calibbev import geometry as g

_PCD_TYPE = {"f4": ("F", 4), "f8": ("F", 8), "u1": ("U", 1), "u2": ("U", 2), "u4": ("U", 4), "i4": ("I", 4)}


def write_image(path: Path, w: int = 64, h: int = 48, seed: int = 0) -> np.ndarray:
    """A random RGB image written as PNG/JPEG (by the extension); returns the RGB pixels."""
    rgb = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(path.suffix, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.tobytes())
    return rgb


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def lzf_literals(data: bytes) -> bytes:
    """A valid LZF stream of literal runs only (no compression; enough to exercise binary_compressed decoding)."""
    out = bytearray()
    for k in range(0, len(data), 32):
        chunk = data[k : k + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def pcd_bytes(rec: np.ndarray, mode: str) -> bytes:
    """A PCD file of the structured array ``rec`` (one field per dtype field, COUNT 1) in DATA ``mode``."""
    names = rec.dtype.names
    types = [_PCD_TYPE[rec.dtype[k].str.lstrip("<|")] for k in names]
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            f"FIELDS {' '.join(names)}\nSIZE {' '.join(str(s) for _, s in types)}\n"
            f"TYPE {' '.join(t for t, _ in types)}\nCOUNT {' '.join('1' for _ in names)}\n"
            f"WIDTH {len(rec)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(rec)}\nDATA {mode}\n").encode()
    if mode == "ascii":
        body = "".join(" ".join(repr(float(r[k])) if rec.dtype[k].kind == "f" else str(int(r[k])) for k in names)
                       + "\n" for r in rec).encode()
    elif mode == "binary":
        body = rec.tobytes()
    else:
        raw = b"".join(np.ascontiguousarray(rec[k]).tobytes() for k in names)
        comp = lzf_literals(raw)
        body = struct.pack("<II", len(comp), len(raw)) + comp
    return head + body


def ring_cloud(n: int = 400, seed: int = 0, t0: float = 1_678_066_887.7) -> np.ndarray:
    """Points in front of a LiDAR (x forward) with x y z intensity ring timestamp fields, as OpenCalib's PCDs."""
    rng = np.random.default_rng(seed)
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                             ("timestamp", "<f8")])
    rec["x"] = rng.uniform(5, 30, n)
    rec["y"] = rng.uniform(-3, 3, n)
    rec["z"] = rng.uniform(-1.5, 1.5, n)
    rec["intensity"] = rng.integers(0, 255, n)
    rec["ring"] = rng.integers(0, 64, n)
    rec["timestamp"] = t0 + np.sort(rng.uniform(0, 0.1, n))
    return rec


def optical_T_forward() -> np.ndarray:
    """``cam_T_lidar`` for a camera at the LiDAR looking along its +x (x_cam = -y, y_cam = -z, z_cam = x)."""
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    return T


def in_image(K: np.ndarray, cam_T_x: np.ndarray, xyz: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """``(uv (N, 2), inside (N,) bool)``: pinhole projection and the points that land in a ``w x h`` image."""
    uv, _, front = g.project_points(K, cam_T_x, xyz.astype(np.float64))
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return uv, inside
