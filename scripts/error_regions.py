#!/usr/bin/env python3
"""Where a disparity map's errors are: splits the pixels of scenes with ground truth into regions of
the true geometry and reports each region's share of the pixels, its bad-3 rate, its share of all
bad-3 pixels and its EPE. Regions (first match wins): `out of view` (the match x - d lies left of the
right image), `occluded` (a pixel further right lands at or left of this one's match: the right
camera does not see it), `near edge` (within 3 px of a jump of the true disparity over 0.5 px), and
`rest`. Tells whether errors sit where a self-supervised photometric loss has no signal (the first
two), at object boundaries, or on plain surfaces.

With `--nir-texture`, `rest` is split by how much texture the left view has in NIR (the standard
deviation of <scene>/left_nir.png over 7x7 pixels, which procedural scenes have): `plain, flat in NIR`
(under 0.02 on [0, 1]) and `plain, textured in NIR`. For the right NIR view, whose texture at the
match is the left NIR's, this says whether the errors sit where the NIR has little to match (E76).

Usage: scripts/error_regions.py [--nir-texture] SCENES PRED
  SCENES: folders <scene>/disp.pfm (e.g. `xstereo simulate procedural --out SCENES`)
  PRED:   <scene>.pfm per scene (e.g. `xstereo infer --folder SCENES --out-dir PRED`)
Needs numpy and OpenCV, as scripts/sgbm.py, whose PFM reader it uses (the venv scripts/sgbm_venv.sh
makes: ~/.cache/xstereo/sgbm-venv/bin/python).
"""
import os
import sys

import numpy as np

from sgbm import read_pfm  # the PFM reader of the SGBM baseline beside this script


def regions(g):
    h, w = g.shape
    xr = np.arange(w)[None, :] - g
    out_of_view = xr < 0
    occluded = np.zeros_like(g, bool)
    for r in range(h):
        m = np.inf
        for c in range(w - 1, -1, -1):
            occluded[r, c] = m <= xr[r, c] - 0.5
            m = min(m, xr[r, c])
    gy, gx = np.gradient(g)
    jump = np.pad((np.abs(gx) + np.abs(gy)) > 0.5, 3)
    edge = np.lib.stride_tricks.sliding_window_view(jump, (7, 7)).any(axis=(2, 3))
    occluded &= ~out_of_view
    edge &= ~(occluded | out_of_view)
    rest = ~(out_of_view | occluded | edge)
    return {"out of view": out_of_view, "occluded": occluded, "near edge": edge, "rest": rest}


FLAT_NIR = 0.02  # local standard deviation of the left NIR (7x7, on [0, 1]) under which a plain pixel counts as flat


def nir_texture(path):
    """The left NIR image's local standard deviation over 7x7 pixels, on [0, 1]."""
    import cv2

    n = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if n is None:
        sys.exit(f"{path}: missing or unreadable (--nir-texture needs each scene's left_nir.png)")
    n = n.astype(np.float64) / 255.0
    m = cv2.blur(n, (7, 7))
    return np.sqrt(np.maximum(cv2.blur(n * n, (7, 7)) - m * m, 0.0))


def main():
    args = sys.argv[1:]
    split_nir = "--nir-texture" in args
    args = [a for a in args if a != "--nir-texture"]
    if len(args) != 2:
        sys.exit(__doc__)
    scenes, pred = args
    totals = {}
    count = 0
    for name in sorted(os.listdir(scenes)):
        gt, p = os.path.join(scenes, name, "disp.pfm"), os.path.join(pred, name + ".pfm")
        if not os.path.exists(gt):
            continue
        if not os.path.exists(p):
            sys.exit(f"{p}: no prediction for scene {name}")
        g, d = read_pfm(gt), read_pfm(p)
        if g.shape != d.shape:
            sys.exit(f"{p}: size {d.shape[1]}x{d.shape[0]}, ground truth {g.shape[1]}x{g.shape[0]}")
        err = np.abs(d - g)
        bad = err > 3
        rg = regions(g)
        if split_nir:
            rest = rg.pop("rest")
            flat = nir_texture(os.path.join(scenes, name, "left_nir.png")) < FLAT_NIR
            if flat.shape != g.shape:
                sys.exit(f"{scenes}/{name}/left_nir.png: size differs from its disp.pfm")
            rg["plain, flat in NIR"] = rest & flat
            rg["plain, textured in NIR"] = rest & ~flat
        for k, m in rg.items():
            t = totals.setdefault(k, [0, 0, 0.0])
            t[0] += m.sum()
            t[1] += (bad & m).sum()
            t[2] += err[m].sum()
        count += 1
    if count == 0:
        sys.exit(f"{scenes}: no <scene>/disp.pfm")
    n = sum(t[0] for t in totals.values())
    b = sum(t[1] for t in totals.values())
    print(f"{count} scenes, {n} pixels, bad-3 {100 * b / n:.1f} %")
    print("| region | share of pixels (%) | bad-3 within (%) | share of all bad-3 (%) | EPE (px) |")
    print("|---|---|---|---|---|")
    for k, (m, bk, e) in totals.items():
        print(f"| {k} | {100 * m / n:.1f} | {100 * bk / max(m, 1):.1f} | {100 * bk / max(b, 1):.1f} | {e / max(m, 1):.2f} |")


if __name__ == "__main__":
    main()
