#!/usr/bin/env python3
"""Does a colour map fitted per scene through a disparity, with no ground truth, make the right NIR
view matchable? An instrument for README E46 (issue 14), beside match_costs.py (E33).

For each procedural scene (left.png VIS, left_nir.png, right.png NIR, disp.pfm) and a model's
outputs on it (`xstereo infer --folder SCENES --out-dir FAKE_DIR --fake-nir fake_nir.png`: its
disparity <scene>.pfm and fake NIR <scene>.fake_nir.png), the left images are:
- the true NIR of the left view, its grey VIS, the model's fake NIR;
- the per-scene colour-map oracle: a cubic RGB->NIR least-squares fit to the true NIR;
- self-fits: the same cubic (and the cubic plus the fake NIR's) fitted instead to the right NIR
  warped onto the left by a disparity: a constant (the scene's true mean, or the model's mean), the
  model's own disparity (what `loss.nir_fit` does during training), or the truth (the ceiling);
  and the cubic fitted in overlapping 32-pixel tiles (`loss.nir_fit_tile = 32`).
Each is scored as in match_costs.py with the SMN's own appearance term (SSIM + L1, aggregated over
5x5 boxes): winner-take-all EPE and bad-3 over integer disparities, and the mean cost at the true
disparity over that at the scene's mean disparity (the training's `sup_nir_ratio`).

Usage: self_fit.py SCENES FAKE_DIR   (needs numpy and opencv: the SGBM venv of scripts/protocol.sh)
"""
import glob
import os
import sys

import numpy as np

from match_costs import box, cubic_terms, grey, shift, ssim_l1
from sgbm import read_pfm

RIDGE = 1e-9  # as the training's (src/colour_fit.rs)


def warp(right, d):
    """right sampled at x - d (linear), and where that lies inside the image."""
    h, w = right.shape
    xs = np.arange(w)[None, :] - d
    x0 = np.floor(xs).astype(int)
    f = xs - x0
    rows = np.arange(h)[:, None]
    out = right[rows, np.clip(x0, 0, w - 1)] * (1 - f) + right[rows, np.clip(x0 + 1, 0, w - 1)] * f
    return out, (xs >= 0) & (xs <= w - 1)


def fit(x, y, mask, clamp=True):
    """x @ c (clamped to [0, 1]) for the ridge least-squares c of x against y over mask."""
    m = mask.reshape(-1)
    xm, ym = x[m], y.reshape(-1)[m]
    c = np.linalg.solve(xm.T @ xm / len(xm) + RIDGE * np.eye(x.shape[1]), xm.T @ ym / len(xm))
    out = (x @ c).reshape(y.shape)
    return np.clip(out, 0, 1) if clamp else out


def fit_tiled(x, y, mask, tile=32):
    """fit() in overlapping tiles, blended by tents (as src/colour_fit.rs' fit_map_tiled): each cell's
    map is fitted over the support of a tent centred on it that falls to 0 one cell away."""
    h, w = y.shape
    acc, wsum = np.zeros((h, w)), np.zeros((h, w))
    ny, nx = max(1, round(h / tile)), max(1, round(w / tile))
    th, tw = h / ny, w / nx
    ty = lambda c: np.clip(1 - np.abs(np.arange(h) + 0.5 - c) / th, 0, None)
    tx = lambda c: np.clip(1 - np.abs(np.arange(w) + 0.5 - c) / tw, 0, None)
    for i in range(ny):
        for j in range(nx):
            wt = np.outer(ty((i + 0.5) * th), tx((j + 0.5) * tw))
            sel = (wt > 0) & mask
            if sel.sum() < 4 * x.shape[1]:
                continue
            c = fit(x, y, sel, clamp=False)
            acc += wt * c
            wsum += wt
    whole = fit(x, y, mask, clamp=False)
    return np.clip(np.where(wsum > 1e-9, acc / np.maximum(wsum, 1e-9), whole), 0, 1)


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    root, fake = sys.argv[1], sys.argv[2]
    res = {}
    for scene in sorted(glob.glob(os.path.join(root, "*", ""))):
        name = os.path.basename(scene.rstrip("/"))
        gt = read_pfm(os.path.join(scene, "disp.pfm"))
        right = grey(os.path.join(scene, "right.png"))
        true_nir = grey(os.path.join(scene, "left_nir.png"))
        x = cubic_terms(os.path.join(scene, "left.png"))
        fk = grey(os.path.join(fake, f"{name}.fake_nir.png"))
        pred = read_pfm(os.path.join(fake, f"{name}.pfm"))
        xf = np.concatenate([x, np.stack([fk.reshape(-1) ** k for k in (1, 2, 3)], 1)], 1)
        lefts = {
            "true NIR": true_nir,
            "grey VIS": grey(os.path.join(scene, "left.png")),
            "the model's fake NIR": fk,
            "a colour map per scene fitted to the true NIR (oracle)": fit(x, true_nir, np.ones_like(true_nir, bool)),
        }
        for dn, d in [
            ("a constant: the true mean", np.full_like(gt, gt.mean())),
            ("a constant: the model's mean", np.full_like(gt, pred.mean())),
            ("the model's disparity", pred),
            ("the true disparity (ceiling)", gt),
        ]:
            wr, m = warp(right, d)
            lefts[f"self-fit cubic, through {dn}"] = fit(x, wr, m)
            lefts[f"self-fit cubic + fake NIR, through {dn}"] = fit(xf, wr, m)
            if "constant" not in dn:
                lefts[f"self-fit cubic in 32-px tiles, through {dn}"] = fit_tiled(x, wr, m)
        dmax = int(np.ceil(gt.max())) + 4
        valid = np.s_[:, dmax:]
        for ln, left in lefts.items():
            vol = np.stack([box(ssim_l1(left, shift(right, d)), 5) for d in range(dmax)])
            err = np.abs(vol.argmin(0) - gt)[valid]
            at_truth = np.take_along_axis(vol, np.clip(np.rint(gt).astype(int), 0, dmax - 1)[None], 0)[0]
            at_mean = vol[int(round(gt.mean()))]
            res.setdefault(ln, []).append(
                (err.mean(), (err > 3).mean() * 100, at_truth[valid].mean() / at_mean[valid].mean())
            )
    print("| left image against the right NIR | WTA EPE (px) | WTA bad-3 (%) | cost at truth / at mean |")
    print("|---|---|---|---|")
    for ln, v in res.items():
        v = np.array(v).mean(0)
        print(f"| {ln} | {v[0]:.2f} | {v[1]:.1f} | {v[2]:.3f} |")


if __name__ == "__main__":
    main()
