#!/usr/bin/env python3
"""OpenCV StereoSGBM baseline on folder-layout scenes (left.png, right.png, disp.pfm).

5x5 blocks, the disparity range from each scene's ground truth (rounded up to 16), invalid pixels
filled from the left neighbour (holes filled), then RMSE, EPE, bad-2 and bad-3 on pixels with ground truth.
Prints one JSON object: {scene: {rmse, epe, bad2, bad3}, "mean": {...}}.
"""
import json, sys
from pathlib import Path
import cv2
import numpy as np


def read_pfm(p):
    with open(p, "rb") as f:
        magic = f.readline().strip()
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    ch = 3 if magic == b"PF" else 1
    return np.flipud(data.reshape(h, w, ch)[:, :, 0]).astype(np.float64)


def sgbm(left, right, max_disp):
    nd = int(np.ceil(max(16, max_disp * 1.1) / 16.0) * 16)
    m = cv2.StereoSGBM_create(minDisparity=0, numDisparities=nd, blockSize=5, P1=8 * 25, P2=32 * 25,
                              uniquenessRatio=5, speckleWindowSize=50, speckleRange=2, disp12MaxDiff=1,
                              mode=cv2.STEREO_SGBM_MODE_SGBM)
    d = m.compute(left, right).astype(np.float64) / 16.0
    # Fill holes (negative = invalid) from the nearest valid pixel to the left, then to the right.
    for row in d:
        valid = row >= 0
        if not valid.any():
            row[:] = 0
            continue
        idx = np.where(valid, np.arange(len(row)), 0)
        np.maximum.accumulate(idx, out=idx)
        first = np.argmax(valid)
        row[:] = np.where(valid, row, row[idx])
        row[:first] = row[first]
    return d


def metrics(d, gt):
    """RMSE, EPE, bad-2 and bad-3 of the disparity d on the pixels where gt is finite."""
    valid = np.isfinite(gt)
    e = np.abs(d[valid] - gt[valid])
    return {"rmse": float(np.sqrt((e**2).mean())), "epe": float(e.mean()),
            "bad2": float(100 * (e > 2).mean()), "bad3": float(100 * (e > 3).mean())}


def main(root):
    out = {}
    for s in sorted(Path(root).iterdir()):
        if not (s / "disp.pfm").exists():
            continue
        gt = read_pfm(s / "disp.pfm")
        l = cv2.imread(str(s / "left.png"), cv2.IMREAD_GRAYSCALE)
        r = cv2.imread(str(s / "right.png"), cv2.IMREAD_GRAYSCALE)
        out[s.name] = metrics(sgbm(l, r, gt[np.isfinite(gt)].max()), gt)
    keys = ["rmse", "epe", "bad2", "bad3"]
    out["mean"] = {k: float(np.mean([v[k] for n, v in out.items()])) for k in keys}
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1])
