#!/usr/bin/env python3
"""The left input of E76's cascade (README, "The procedural protocol"): for each procedural scene, the
left VIS's cubic RGB->NIR map (20 monomials) fitted in 32-px tent-blended tiles (as
`loss.nir_fit_tile = 32`) to the right NIR warped onto the left by a first model's disparity (no
labels), written as the `left.png` of a folder scene beside links to its right view, ground truth and
left NIR rendering. A probe: the product has no such mode.

Usage: scripts/fit_left.py SCENES PRED OUT
  SCENES: folders <scene>/{left.png, right.png, disp.pfm, left_nir.png} (`xstereo simulate procedural`)
  PRED:   <scene>.pfm per scene, the first model's disparity (`xstereo infer --folder SCENES --out-dir PRED`)
  OUT:    the scenes with the fitted left view
Needs numpy and OpenCV (the venv of scripts/sgbm_venv.sh), as scripts/self_fit.py, whose fit it uses.
"""
import glob
import os
import sys

import cv2
import numpy as np

from match_costs import cubic_terms
from self_fit import fit_tiled, warp
from sgbm import read_pfm


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    src, pred, out = sys.argv[1:4]
    scenes = sorted(glob.glob(os.path.join(src, "*", "disp.pfm")))
    if not scenes:
        sys.exit(f"{src}: no <scene>/disp.pfm")
    for gt in scenes:
        d = os.path.dirname(gt)
        n = os.path.basename(d)
        p = os.path.join(pred, n + ".pfm")
        if not os.path.exists(p):
            sys.exit(f"{p}: no prediction for scene {n}")
        r = cv2.imread(os.path.join(d, "right.png"), cv2.IMREAD_GRAYSCALE)
        if r is None:
            sys.exit(f"{d}/right.png: missing or unreadable")
        r = r.astype(np.float64) / 255
        y, mask = warp(r, read_pfm(p))
        img = fit_tiled(cubic_terms(os.path.join(d, "left.png")), y, mask)
        os.makedirs(os.path.join(out, n), exist_ok=True)
        cv2.imwrite(os.path.join(out, n, "left.png"), np.round(img * 255).astype(np.uint8))
        for f in ["right.png", "disp.pfm", "left_nir.png"]:
            dst = os.path.join(out, n, f)
            if not os.path.exists(dst) and os.path.exists(os.path.join(d, f)):
                os.symlink(os.path.realpath(os.path.join(d, f)), dst)
    print(f"{len(scenes)} scenes written to {out}")


if __name__ == "__main__":
    main()
