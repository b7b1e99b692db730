#!/usr/bin/env python3
"""Which matching cost, on which left image, lets plain winner-take-all matching find the truth?

An instrument for README E33 (issue 14): if a left image carries the right view's texture, some
per-pixel cost between it and the right NIR view has its minimum at the true disparity. Scenes are a
procedural folder (left.png VIS, left_nir.png, right.png NIR, disp.pfm). The left images are:
- the true NIR of the left view;
- its grey VIS;
- two colour-map oracles of what recolouring alone can give: cubic RGB->NIR least-squares fits to
  the true NIR, one for all the scenes at once and one per scene;
- a translator's fake NIR, from `xstereo infer --folder ... --fake-nir fake_nir.png`.
Four costs, each aggregated over 5x5 boxes into a cost volume over integer disparities: the SMN's own
appearance term (0.9 (1 - SSIM_5x5)/2 + 0.1 L1), a soft census transform (7x7, as UnFlow's ternary
loss), zero-mean NCC (7x7) and the L1 of Sobel gradients. It prints the winner-take-all EPE and bad-3
(pixels with a match: the left border of the largest disparity is excluded), and the mean cost at the
true disparity over that at each scene's mean disparity (as the training's `sup_nir_ratio`: under 1,
the cost prefers the truth).

Usage: match_costs.py SCENES FAKE_DIR   (needs numpy and opencv: the SGBM venv of scripts/protocol.sh)
"""
import glob
import os
import sys

import cv2
import numpy as np

from sgbm import read_pfm  # the PFM reader of the SGBM baseline beside this script


def grey(path):
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        sys.exit(f"match_costs: cannot read the image {path}")
    return img.astype(np.float64) / 255


def cubic_terms(path):
    """The 20 monomials of degree <= 3 of a VIS image's r, g, b, one row per pixel."""
    rgb = cv2.imread(path, cv2.IMREAD_COLOR)[:, :, ::-1].reshape(-1, 3).astype(np.float64) / 255
    r, g, b = rgb.T
    terms = [np.ones_like(r)]
    for i in range(1, 4):
        for a in range(i + 1):
            for c in range(i - a + 1):
                terms.append(r**a * g**c * b ** (i - a - c))
    return np.stack(terms, 1)


def colour_map(path, nir, coef=None):
    """A left VIS through a cubic RGB->NIR polynomial: `coef`, or else the one fitted to `nir`."""
    x = cubic_terms(path)
    if coef is None:
        coef, *_ = np.linalg.lstsq(x, nir.reshape(-1), rcond=None)
    return np.clip(x @ coef, 0, 1).reshape(nir.shape)


def box(x, k):
    return cv2.blur(x, (k, k), borderType=cv2.BORDER_REFLECT)


def shift(r, d):
    """r sampled at x - d (the left view's match in the right view), edge-replicated."""
    if d == 0:
        return r.copy()
    out = np.empty_like(r)
    out[:, d:] = r[:, :-d]
    out[:, :d] = r[:, :1]
    return out


def ssim_l1(x, y, k=5, alpha=0.9):
    mx, my = box(x, k), box(y, k)
    sx, sy, sxy = box(x * x, k) - mx * mx, box(y * y, k) - my * my, box(x * y, k) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sx + sy + c2))
    return alpha * np.clip((1 - s) / 2, 0, 1) + (1 - alpha) * np.abs(x - y)


def census(x, k=7):
    r = k // 2
    p = np.pad(x, r, mode="reflect")
    h, w = x.shape
    bits = []
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dy or dx:
                d = p[r + dy : r + dy + h, r + dx : r + dx + w] - x
                bits.append(d / np.sqrt(0.81 + d * d))
    return np.stack(bits)


def census_cost(cx, cy):
    d = (cx - cy) ** 2
    return (d / (0.1 + d)).mean(0)


def zncc(x, y, k=7):
    mx, my = box(x, k), box(y, k)
    sx, sy, sxy = box(x * x, k) - mx * mx, box(y * y, k) - my * my, box(x * y, k) - mx * my
    return 1 - sxy / np.sqrt(np.maximum(sx * sy, 1e-6))


def gradients(x, y):
    g = lambda z, dx, dy: cv2.Sobel(z, cv2.CV_64F, dx, dy, ksize=3)
    return np.abs(g(x, 1, 0) - g(y, 1, 0)) + np.abs(g(x, 0, 1) - g(y, 0, 1))


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    root, fake = sys.argv[1], sys.argv[2]
    costs = ["ssim_l1", "census", "zncc", "gradients"]
    res = {}
    scenes = sorted(glob.glob(os.path.join(root, "*", "")))
    # One cubic for all scenes (what a translator that learned one recolouring could give).
    x = np.concatenate([cubic_terms(os.path.join(s, "left.png")) for s in scenes])
    y = np.concatenate([grey(os.path.join(s, "left_nir.png")).reshape(-1) for s in scenes])
    shared, *_ = np.linalg.lstsq(x, y, rcond=None)
    for scene in scenes:
        name = os.path.basename(scene.rstrip("/"))
        gt = read_pfm(os.path.join(scene, "disp.pfm"))
        right = grey(os.path.join(scene, "right.png"))
        true_nir = grey(os.path.join(scene, "left_nir.png"))
        lefts = {
            "true NIR": true_nir,
            "grey VIS": grey(os.path.join(scene, "left.png")),
            "one colour map for all scenes (oracle)": colour_map(os.path.join(scene, "left.png"), true_nir, shared),
            "a colour map per scene (oracle)": colour_map(os.path.join(scene, "left.png"), true_nir),
            "fake NIR": grey(os.path.join(fake, f"{name}.fake_nir.png")),
        }
        dmax = int(np.ceil(gt.max())) + 4
        c_right = census(right)
        valid = np.s_[:, dmax:]
        for ln, left in lefts.items():
            c_left = census(left)
            for cn in costs:
                vol = []
                for d in range(dmax):
                    r = shift(right, d)
                    if cn == "ssim_l1":
                        c = ssim_l1(left, r)
                    elif cn == "census":
                        c = census_cost(c_left, np.stack([shift(b, d) for b in c_right]))
                    elif cn == "zncc":
                        c = zncc(left, r)
                    else:
                        c = gradients(left, r)
                    vol.append(box(c, 5))
                vol = np.stack(vol)
                err = np.abs(vol.argmin(0) - gt)[valid]
                at_truth = np.take_along_axis(vol, np.clip(np.rint(gt).astype(int), 0, dmax - 1)[None], 0)[0]
                at_mean = vol[int(round(gt.mean()))]
                res.setdefault((ln, cn), []).append(
                    (err.mean(), (err > 3).mean() * 100, at_truth[valid].mean() / at_mean[valid].mean())
                )
    print("| left image | cost | WTA EPE (px) | WTA bad-3 (%) | cost at truth / at mean |")
    print("|---|---|---|---|---|")
    for (ln, cn), v in res.items():
        v = np.array(v).mean(0)
        print(f"| {ln} | {cn} | {v[0]:.2f} | {v[1]:.1f} | {v[2]:.3f} |")


if __name__ == "__main__":
    main()
