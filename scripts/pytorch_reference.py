#!/usr/bin/env python3
"""PyTorch-eager reference of xstereo's training iteration and inference, for `bench` comparisons.

The same networks (F-cycleGAN with 4+4 residual blocks, 70x70 PatchGAN, DispNetS), the same losses
and the same four steps, each on its own torch.optim.Adam, at a width multiplier. It prints one JSON
line with the keys of `xstereo bench`. Written as the leanest plain eager code a PyTorch user would
write for this iteration, so that a ratio against it means something:
- one GAN forward serves steps 1 and 2; step 1 sees only detached fakes, and step 2 freezes the
  discriminators (requires_grad off) instead of recording them;
- step 2 in two directions (`--g-backward split`, the default): the translations are made
  before step 1, and each direction's cycle, reconstruction and terms after it, differentiated on their
  own (the two share no graph, so one direction's graph is freed before the other's is built; the
  gradients add up in .grad). `joint` builds the whole GAN forward before step 1 and differentiates
  L_G whole. `cut` (xstereo's since 2026-12-21) cuts each direction's graph at its fake: the
  adversarial term and the cycle are built on the fake as a leaf and differentiated first, then the
  fake's own graph with the reconstruction and <fake, gradient at the leaf> (the same gradient; the
  cycle's graph and the reconstruction's are never alive at once). With it, `--fake-a recompute`
  (`train.gan_translations = "recompute"`) makes step 1's fake VIS under torch.no_grad() and step 2's
  B direction translates again with a graph after its cycle's graph is freed (one more STN forward;
  one direction's graph at a time); `--fake-b recompute` does the same for the fake NIR (both:
  `recompute_both`, the translation's graph and the cycle's never alive at once either);
- step 3 translates under torch.no_grad() (the SMN sees detached translations); step 4 either keeps
  that pass's graph (`--step4 keep`: the translations are then computed with a graph in step 3, the
  paper's order), recomputes the translations with a graph (`--step4 recompute`, the default: one more
  STN forward, no STN graph alive while the SMN runs its forward and backward, and one view's graph
  at a time in step 4, each view's term differentiated on its own), or runs first
  (`--step4 first`, xstereo's order with `keep`: step 3's translations with a graph, the SMN's
  disparities under torch.no_grad(), step 4, then step 3 on the detached translations: one more SMN
  forward without a graph, and no STN graph alive while the SMN trains);
- in-place ReLU / LeakyReLU wherever autograd allows it (after convolutions and instance norms, whose
  backward does not need their output);
- zero_grad(set_to_none=True) (PyTorch 2's default), inference under torch.inference_mode();
- `--colour-path` (`model.stn_colour_path`): a 1x1-convolution MLP of the input added to each
  cross-spectral translation's logits (cycles included, reconstructions not);
- `--supervision both` (`loss.supervision = "both"`, cpu-small's before E51): the SMN's loss on both
  spectra at once, left [VIS, fake NIR] against right [fake VIS, NIR] as six-channel images, as
  xstereo does;
- `--nir-fit TILE` (`loss.nir_fit`, cpu-small's, with `loss.nir_fit_tile`; 0: one map per image): the
  left image of the NIR appearance term is a cubic colour map of the left VIS and the fake NIR fitted
  per image (per tile, tent-blended) to the right NIR warped by the SMN's detached disparity, under
  torch.no_grad(), in float64 with torch.linalg.solve, as `src/colour_fit.rs`;
- `--infer-only`: no training iterations, inference alone (a quiet, short check of the inference path);
- `--precision bf16`: torch.autocast(bfloat16) around the networks, outputs cast to fp32 for the losses
  (what xstereo's `train.precision = "bf16"` does).
Run it with the PyTorch that libtorch comes from:

    $(scripts/libtorch.sh)/../../../../bin/python scripts/pytorch_reference.py --width 0.25 --size 128x128 --batch 4
"""
import argparse, json, math, resource, statistics, time
import torch, torch.nn as nn, torch.nn.functional as Fn


def ch(c, w):
    return max(1, round(c * w))


def gauss(m):
    if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
        nn.init.normal_(m.weight, 0.0, 0.02)
        nn.init.zeros_(m.bias)


def inorm(x):
    return Fn.instance_norm(x, eps=1e-5)


class Res(nn.Module):
    def __init__(s, c):
        super().__init__()
        s.c1, s.c2 = nn.Conv2d(c, c, 3), nn.Conv2d(c, c, 3)

    def forward(s, x):
        y = Fn.relu(inorm(s.c1(Fn.pad(x, (1, 1, 1, 1), "reflect"))), inplace=True)
        return x + inorm(s.c2(Fn.pad(y, (1, 1, 1, 1), "reflect")))


class Enc(nn.Module):
    def __init__(s, w, n):
        super().__init__()
        a, b, c = ch(64, w), ch(128, w), ch(256, w)
        s.c1, s.d1, s.d2 = nn.Conv2d(3, a, 7), nn.Conv2d(a, b, 3, 2, 1), nn.Conv2d(b, c, 3, 2, 1)
        s.res = nn.Sequential(*[Res(c) for _ in range(n)])

    def forward(s, x):
        y = Fn.relu(inorm(s.c1(Fn.pad(x, (3, 3, 3, 3), "reflect"))), inplace=True)
        y = Fn.relu(inorm(s.d1(y)), inplace=True)
        return s.res(Fn.relu(inorm(s.d2(y)), inplace=True))


def up_layer(cin, cout, how):
    """x2 upsampling: transposed 3x3 (CycleGAN's) or nearest x2 + conv 3x3 (`model.stn_upsample`)."""
    if how == "transpose":
        return nn.ConvTranspose2d(cin, cout, 3, 2, 1, output_padding=1)
    return nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(cin, cout, 3, 1, 1))


class Dec(nn.Module):
    def __init__(s, w, n, up="transpose", out_ch=3):
        super().__init__()
        a, b, c = ch(64, w), ch(128, w), ch(256, w)
        s.res = nn.Sequential(*[Res(c) for _ in range(n)])
        s.u1, s.u2 = up_layer(c, b, up), up_layer(b, a, up)
        s.out = nn.Conv2d(a, out_ch, 7)

    def forward(s, x, extra=None):
        y = Fn.relu(inorm(s.u1(s.res(x))), inplace=True)
        y = Fn.relu(inorm(s.u2(y)), inplace=True)
        logits = s.out(Fn.pad(y, (3, 3, 3, 3), "reflect"))
        img = torch.tanh(logits if extra is None else logits + extra).float()
        return img.expand(-1, 3, -1, -1) if img.shape[1] == 1 else img


class ColourPath(nn.Module):
    """`model.stn_colour_path`: 1x1 convolutions 3 -> 16 -> 16 -> out added to a translation's logits."""
    def __init__(s, out_ch):
        super().__init__()
        s.c1, s.c2, s.c3 = nn.Conv2d(3, 16, 1), nn.Conv2d(16, 16, 1), nn.Conv2d(16, out_ch, 1)

    def forward(s, x):
        return s.c3(Fn.relu(s.c2(Fn.relu(s.c1(x), inplace=True)), inplace=True))


class PatchGan(nn.Module):
    def __init__(s, w):
        super().__init__()
        a, b, c, d = ch(64, w), ch(128, w), ch(256, w), ch(512, w)
        s.l = nn.ModuleList([nn.Conv2d(3, a, 4, 2, 1), nn.Conv2d(a, b, 4, 2, 1), nn.Conv2d(b, c, 4, 2, 1), nn.Conv2d(c, d, 4, 1, 1)])
        s.out = nn.Conv2d(d, 1, 4, 1, 1)

    def forward(s, x):
        y = Fn.leaky_relu(s.l[0](x), 0.2, inplace=True)
        for l in s.l[1:]:
            y = Fn.leaky_relu(inorm(l(y)), 0.2, inplace=True)
        return s.out(y).float()


class DispNet(nn.Module):
    def __init__(s, cin, w, eta=0.008):
        super().__init__()
        t = [(64, 7, 2), (128, 5, 2), (256, 5, 2), (256, 3, 1), (512, 3, 2), (512, 3, 1), (512, 3, 2), (512, 3, 1), (1024, 3, 2), (1024, 3, 1)]
        s.enc = nn.ModuleList()
        for co, k, st in t:
            s.enc.append(nn.Conv2d(cin, ch(co, w), k, st, (k - 1) // 2))
            cin = ch(co, w)
        s.pr6 = nn.Conv2d(cin, 2, 3, 1, 1)
        up, skip = [512, 256, 128, 64, 32], [512, 512, 256, 128, 64]
        s.up, s.ic, s.pr = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        prev = ch(1024, w)
        for u, sk in zip(up, skip):
            u = ch(u, w)
            s.up.append(nn.ConvTranspose2d(prev, u, 4, 2, 1))
            s.ic.append(nn.Conv2d(u + 2 + ch(sk, w), u, 3, 1, 1))
            s.pr.append(nn.Conv2d(u, 2, 3, 1, 1))
            prev = u
        for m in s.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight)
                nn.init.zeros_(m.bias)
        s.eta = eta

    def forward(s, x):
        f = []
        y = x
        for c in s.enc:
            y = Fn.leaky_relu(c(y), 0.1, inplace=True)
            f.append(y)
        skips = [f[7], f[5], f[3], f[1], f[0]]
        raw = s.pr6(y)
        outs = []
        for i in range(5):
            u = Fn.leaky_relu(s.up[i](y), 0.1, inplace=True)
            r = Fn.interpolate(raw, size=u.shape[2:], mode="bilinear", align_corners=False)
            y = Fn.leaky_relu(s.ic[i](torch.cat([u, r, skips[i]], 1)), 0.1, inplace=True)
            raw = s.pr[i](y)
            outs.append(raw)
        return [torch.clamp(r.float() * s.eta, 0, 1) for r in reversed(outs[1:])]


def warp(img, d, sign):
    n, _, h, w = img.shape
    xs = torch.arange(w, dtype=img.dtype, device=img.device).view(1, 1, 1, w)
    ys = torch.arange(h, dtype=img.dtype, device=img.device).view(1, 1, h, 1)
    xsrc = xs + d * sign
    gx = xsrc * (2.0 / max(w - 1, 1)) - 1
    gy = (ys * (2.0 / max(h - 1, 1)) - 1).expand(n, 1, h, w)
    grid = torch.cat([gx, gy], 1).permute(0, 2, 3, 1)
    out = Fn.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out, ((xsrc >= 0) & (xsrc <= w - 1)).to(img.dtype)


def masked_mean(x, m):
    return (x * m).sum() / (m.sum() * x.shape[1]).clamp_min(1)


def ssim(x, y):
    pool = lambda t: Fn.avg_pool2d(Fn.pad(t, (2, 2, 2, 2), "reflect"), 5, 1)
    mx, my = pool(x), pool(y)
    sx, sy, sxy = pool(x * x) - mx**2, pool(y * y) - my**2, pool(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sx + sy + c2))


def appearance(i, r, m):
    d = torch.clamp((1 - ssim(i, r)) * 0.5, 0, 1)
    return masked_mean(0.9 * d + 0.1 * (i - r).abs(), m)


def smooth(d, i):
    dx = lambda t: t[:, :, :, :-1] - t[:, :, :, 1:]
    dy = lambda t: t[:, :, :-1, :] - t[:, :, 1:, :]
    return (dx(d).abs() * torch.exp(-dx(i).abs().mean(1, keepdim=True))).mean() + (dy(d).abs() * torch.exp(-dy(i).abs().mean(1, keepdim=True))).mean()


def smn_loss(disp, sl, sr):
    ap = ds = lr = 0
    for s, d in enumerate(disp):
        dl, dr = d[:, 0:1], d[:, 1:2]
        h, w = dl.shape[2:]
        il, ir = Fn.adaptive_avg_pool2d(sl, (h, w)), Fn.adaptive_avg_pool2d(sr, (h, w))
        rl, ml = warp(ir, dl * w, -1)
        rr, mr = warp(il, dr * w, 1)
        ap = ap + appearance(il, rl, ml) + appearance(ir, rr, mr)
        ds = ds + (smooth(dl, il) + smooth(dr, ir)) / 2**s
        lr = lr + (dl - warp(dr, dl * w, -1)[0]).abs().mean() + (dr - warp(dl, dr * w, 1)[0]).abs().mean()
    return ap + 0.2 * ds + 0.1 * lr


def cubic_terms(x):
    c = [x[:, i : i + 1] for i in range(x.shape[1])]
    t = [torch.ones_like(c[0])]
    for i in range(len(c)):
        t.append(c[i])
        for j in range(i, len(c)):
            t.append(c[i] * c[j])
            for k in range(j, len(c)):
                t.append(c[i] * c[j] * c[k])
    return torch.cat(t, 1)


def fit_map(f, y, m, ridge=1e-9):
    n, k, h, w = f.shape
    x, m, y = f.double().view(n, k, h * w), m.double().view(n, 1, h * w), y.double().view(n, h * w, 1)
    cnt = m.sum(2, keepdim=True).clamp_min(1)
    xm = x * m
    A = xm @ x.transpose(1, 2) / cnt + ridge * torch.eye(k, dtype=torch.float64, device=f.device)
    c = torch.linalg.solve(A, xm @ y / cnt)
    return (c.transpose(1, 2) @ x).view(n, 1, h, w).clamp(0, 1)


def fit_tiled(f, y, m, tile):
    n, k, h, w = f.shape
    ny, nx = max(1, round(h / tile)), max(1, round(w / tile))
    th, tw = h / ny, w / nx
    def tent(c, t, ln):
        lo, hi = max(0, math.floor(c - t) + 1), min(ln, math.ceil(c + t))
        xs = torch.arange(lo, hi, dtype=torch.float64, device=f.device)
        return lo, hi - lo, (1 - (xs + 0.5 - c).abs() / t).clamp_min(0)
    acc = torch.zeros(n, 1, h, w, dtype=torch.float64, device=f.device)
    wsum = torch.zeros_like(acc)
    for i in range(ny):
        y0, hy, wy = tent((i + 0.5) * th, th, h)
        for j in range(nx):
            x0, wxl, wx = tent((j + 0.5) * tw, tw, w)
            win = lambda t: t[:, :, y0 : y0 + hy, x0 : x0 + wxl]
            mm = win(m)
            enough = (mm.double().sum((1, 2, 3), keepdim=True) >= 4 * k).double()
            wt = wy.view(1, 1, hy, 1) * wx.view(1, 1, 1, wxl) * enough
            acc[:, :, y0 : y0 + hy, x0 : x0 + wxl] += fit_map(win(f), win(y), mm) * wt
            wsum[:, :, y0 : y0 + hy, x0 : x0 + wxl] += wt.expand(n, 1, hy, wxl)
    out = torch.where(wsum > 1e-9, acc / wsum.clamp_min(1e-9), fit_map(f, y, m))
    return out.clamp(0, 1)


def nir_fit(vis, nir, fake, dl, tile):
    """`loss.nir_fit`: vis, nir, fake in [0, 1]; dl the finest left disparity in pixels at full size."""
    with torch.no_grad():
        target, mask = warp(nir.mean(1, keepdim=True), dl, -1)
        g = fake.mean(1, keepdim=True)
        f = torch.cat([cubic_terms(vis), g * g, g**3, g], 1)
        out = fit_tiled(f, target, mask, tile) if tile > 0 else fit_map(f, target, mask)
        return out.float().expand(-1, nir.shape[1], -1, -1)


class Pool:
    def __init__(s, n):
        s.n, s.imgs = n, []

    def query(s, x):
        out = []
        for i in range(x.shape[0]):
            im = x[i : i + 1]
            if len(s.imgs) < s.n:
                s.imgs.append(im.clone())
                out.append(im)
            elif torch.rand(1).item() > 0.5:
                j = int(torch.randint(0, s.n, (1,)))
                out.append(s.imgs[j])
                s.imgs[j] = im.clone()
            else:
                out.append(im)
        return torch.cat(out, 0)


def peak_mb(field="VmHWM"):
    """This process's peak resident memory since the last `reset_peak` (Linux's VmHWM; None elsewhere),
    or with field="VmRSS" its resident memory now."""
    try:
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) / 1024.0 for l in f if l.startswith(field + ":"))
    except (OSError, StopIteration):
        return None


def reset_peak():
    """Restarts the peak resident memory at the current one (as xstereo's trainer at each step boundary)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument("--smn-width", type=float, default=None)
    ap.add_argument("--size", default="512x384")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--pool", type=int, default=50)
    ap.add_argument("--device", default="cpu", help="cpu or cuda (timings synchronise the GPU)")
    ap.add_argument("--step4", choices=["keep", "recompute", "first"], default="recompute",
                    help="step 4's translations: the graph of step 3's pass, a new pass with a graph, or step 3's "
                         "pass with its graph and step 4 run before step 3's backward (first, as xstereo with keep)")
    ap.add_argument("--g-backward", choices=["split", "joint", "cut"], default="split",
                    help="step 2: each direction's terms differentiated on their own, one graph alive at a time "
                         "(split), that with each direction's graph cut at the fake (cut, as xstereo), or L_G "
                         "whole after the whole GAN forward (joint)")
    ap.add_argument("--fake-a", choices=["keep", "recompute"], default="keep",
                    help="train.gan_translations: the NIR view's translation for steps 1-2 with its graph, or "
                         "without one for step 1 and again with one in step 2 after its cycle (needs --g-backward cut)")
    ap.add_argument("--fake-b", choices=["keep", "recompute"], default="keep",
                    help="the same for the VIS view's translation (with --fake-a recompute: "
                         "train.gan_translations = \"recompute_both\")")
    ap.add_argument("--precision", choices=["fp32", "bf16"], default="fp32")
    ap.add_argument("--upsample", choices=["transpose", "resize"], default="transpose", help="model.stn_upsample")
    ap.add_argument("--grey-nir", action="store_true", help="model.grey_nir: G_B outputs one channel, replicated")
    ap.add_argument("--colour-path", action="store_true", help="model.stn_colour_path: a 1x1 MLP of the input per translation")
    ap.add_argument("--supervision", choices=["nir", "both"], default="nir",
                    help="loss.supervision: the SMN's loss on fake NIR left / NIR right, or on both spectra at once "
                         "(left [VIS, fake NIR] against right [fake VIS, NIR], six channels, as xstereo)")
    ap.add_argument("--nir-fit", type=int, default=-1, help="loss.nir_fit with loss.nir_fit_tile = TILE (0: one map per image; -1: off)")
    ap.add_argument("--infer-only", action="store_true", help="time inference only (no training iterations)")
    a = ap.parse_args()
    if "recompute" in (a.fake_a, a.fake_b) and a.g_backward != "cut":
        ap.error("--fake-a / --fake-b recompute need --g-backward cut")
    dev = torch.device(a.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True
    if a.threads:
        torch.set_num_threads(a.threads)
    w, h = map(int, a.size.split("x"))
    sw = a.smn_width if a.smn_width is not None else a.width
    torch.manual_seed(0)
    F, GA, GB = Enc(a.width, 4), Dec(a.width, 4, a.upsample), Dec(a.width, 4, a.upsample, 1 if a.grey_nir else 3)
    DA, DB = PatchGan(a.width), PatchGan(a.width)
    for m in (F, GA, GB, DA, DB):
        m.apply(gauss)
    S = DispNet(12, sw)
    # The colour paths (or none): PB(x) is added to G_B's logits of x's translation, PA(x) to G_A's.
    PB, PA = (ColourPath(1 if a.grey_nir else 3), ColourPath(3)) if a.colour_path else (None, None)
    path = lambda P, x: P(x) if P is not None else None

    def translation(how, G, P, x):
        """(F's encoding, the translation) with a graph, or (None, the translation) without one where
        `how` is "recompute" (step 2 makes it again)."""
        if how == "recompute":
            with torch.no_grad():
                return None, G(F(x), path(P, x))
        e = F(x)
        return e, G(e, path(P, x))

    # A disparity map at the inputs' size, in pixels, detached (step 4's warps).
    disp_px = lambda d: Fn.interpolate(d.detach(), size=(h, w), mode="bilinear", align_corners=False) * w
    for m in (F, GA, GB, DA, DB, S, PB, PA):
        if m is not None:
            m.to(dev)
    stn = list(F.parameters()) + list(GA.parameters()) + list(GB.parameters())
    if a.colour_path:
        stn += list(PB.parameters()) + list(PA.parameters())
    opt_d = torch.optim.Adam(list(DA.parameters()) + list(DB.parameters()), 2e-4, betas=(0.5, 0.999))
    opt_g = torch.optim.Adam(stn, 2e-4, betas=(0.5, 0.999))
    opt_s = torch.optim.Adam(S.parameters(), 2e-4, betas=(0.9, 0.999))
    opt_x = torch.optim.Adam(stn, 2e-4, betas=(0.5, 0.999))
    pa, pb = Pool(a.pool), Pool(a.pool)
    flip = lambda x: torch.where(torch.rand(x.shape[0], 1, 1, 1, device=x.device) < 0.5, x.flip(3), x)
    unit = lambda x: (x + 1) * 0.5
    times, steps = [], [[], [], [], []]
    step_peak = [0.0] * 4
    base_rss = peak_mb("VmRSS")  # the networks, optimisers and pools built, nothing run: the static memory
    cast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=a.precision == "bf16")
    disc = list(DA.parameters()) + list(DB.parameters())
    for it in range(0 if a.infer_only else a.warmup + a.iters):
        A = torch.rand(a.batch, 3, h, w, device=dev) * 2 - 1
        B = torch.rand(a.batch, 3, h, w, device=dev) * 2 - 1
        sync()
        reset_peak()
        t0 = time.perf_counter()
        tt = t0
        ai, bi = flip(A), flip(B)
        with cast:
            xa, fb = translation(a.fake_b, GB, PB, ai)
            xb, fa = translation(a.fake_a, GA, PA, bi)
            # Each direction's cycle and reconstruction (A -> B -> A and A's, or B's).
            rest_a = lambda: (GA(F(fb), path(PA, fb)), GA(xa))
            rest_b = lambda: (GB(F(fa), path(PB, fa)), GB(xb))
            if a.g_backward == "joint":
                (ca, ra), (cb, rb) = rest_a(), rest_b()
        # Step 1
        opt_d.zero_grad(set_to_none=True)
        with cast:
            sa, sfa = DA(ai), DA(pa.query(fa.detach()))
            sb, sfb = DB(bi), DB(pb.query(fb.detach()))
        la = 0.5 * ((sa - 1) ** 2).mean() + 0.5 * (sfa**2).mean()
        lb = 0.5 * ((sb - 1) ** 2).mean() + 0.5 * (sfb**2).mean()
        (la + lb).backward()
        opt_d.step()
        sync(); t1 = time.perf_counter(); s1 = t1 - tt; tt = t1; p1 = peak_mb(); reset_peak()
        # Step 2
        for p in disc:
            p.requires_grad_(False)
        opt_g.zero_grad(set_to_none=True)
        term = lambda D, fake, cyc, rec, real: ((D(fake) - 1) ** 2).mean() + 10 * (cyc - real).abs().mean() + 5 * (rec - real).abs().mean()
        if a.g_backward == "joint":
            with cast:
                lg = term(DB, fb, ca, ra, ai) + term(DA, fa, cb, rb, bi)
            lg.backward()
        elif a.g_backward == "cut":
            # Each direction's graph cut at the fake: the adversarial term and the cycle on the fake
            # as a leaf first (their graph freed, the gradient at the fake left in leaf.grad), then the
            # fake's own graph with the reconstruction and <fake, that gradient>.
            for D, dirn, real in ((DB, "a", ai), (DA, "b", bi)):
                with cast:
                    if dirn == "a":  # fake NIR: made by G_B (colour path P_B), reconstruction by G_A
                        fake, x, G, Gf, Pf, back = fb, xa, GA, GB, PB, lambda t: GA(F(t), path(PA, t))
                    else:
                        fake, x, G, Gf, Pf, back = fa, xb, GB, GA, PA, lambda t: GB(F(t), path(PB, t))
                    leaf = fake.detach().requires_grad_(True)
                    down = ((D(leaf) - 1) ** 2).mean() + 10 * (back(leaf) - real).abs().mean()
                down.backward()
                with cast:
                    if x is None:  # --fake-a / --fake-b recompute: the translation again, with a graph,
                        x, fake = translation("keep", Gf, Pf, real)  # now that the cycle's graph is freed
                    up = 5 * (G(x) - real).abs().mean() + (fake * leaf.grad).sum()
                up.backward()
                del leaf, down, up, fake, x
        else:
            # The two directions share no graph: each one's terms are built and differentiated
            # (its graph freed) before the other's, and the gradients add up in .grad.
            for D, fake, rest, real in ((DB, fb, rest_a, ai), (DA, fa, rest_b, bi)):
                with cast:
                    cyc, rec = rest()
                    lg = term(D, fake, cyc, rec, real)
                lg.backward()
                del cyc, rec, lg
        opt_g.step()
        for p in disc:
            p.requires_grad_(True)
        del xa, xb, fb, fa
        if a.g_backward == "joint":
            del ca, cb, ra, rb
        sync(); t1 = time.perf_counter(); s2 = t1 - tt; tt = t1; p2 = peak_mb(); reset_peak()
        translate = lambda: (GB(F(A), path(PB, A)), GA(F(B), path(PA, B)))
        inputs = lambda fbl, far: torch.cat([inorm(torch.cat([A, fbl.detach()], 1)), inorm(torch.cat([far.detach(), B], 1))], 1)

        def step3(fbl, far):
            opt_s.zero_grad(set_to_none=True)
            with cast:
                disp = S(inputs(fbl, far))
            nir_l = unit(fbl.detach())
            if a.nir_fit >= 0:
                d0 = Fn.interpolate(disp[0][:, 0:1].detach().float(), size=(h, w), mode="bilinear", align_corners=False) * w
                nir_l = nir_fit(unit(A), unit(B), nir_l, d0, a.nir_fit)
            if a.supervision == "both":
                ls = smn_loss(disp, torch.cat([unit(A), nir_l], 1), unit(torch.cat([far.detach(), B], 1)))
            else:
                ls = smn_loss(disp, nir_l, unit(B))
            ls.backward()
            opt_s.step()
            return disp

        def step4(fbl, far, disp):
            opt_x.zero_grad(set_to_none=True)
            dl, dr = disp_px(disp[0][:, 0:1]), disp_px(disp[0][:, 1:2])
            wr, ml = warp(B, dl, -1)
            wl, mr = warp(A, dr, 1)
            lx = 20 * (masked_mean((fbl - wr).abs(), ml) + masked_mean((far - wl).abs(), mr))
            lx.backward()
            opt_x.step()

        def step4_by_view(disp):
            # The translations again with a graph, one view at a time: the loss is a sum of one term
            # per view, so each view's graph is differentiated and freed before the other's is built.
            opt_x.zero_grad(set_to_none=True)
            for k, (G, P, x, other, sign) in enumerate(((GB, PB, A, B, -1), (GA, PA, B, A, 1))):
                warped, m = warp(other, disp_px(disp[0][:, k:k + 1]), sign)
                with cast:
                    fake = G(F(x), path(P, x))
                (20 * masked_mean((fake - warped).abs(), m)).backward()
                del fake
            opt_x.step()

        if a.step4 == "first":
            # Step 4 before step 3: the translations with a graph, the SMN's disparities without one,
            # step 4 (freeing the translation graph), then step 3 on the same detached translations
            # (the same two updates: step 4 uses step 3's disparities from before the SMN's update).
            with cast:
                fbl, far = translate()
                with torch.no_grad():
                    disp0 = S(inputs(fbl, far))
            step4(fbl, far, disp0)
            fbl, far = fbl.detach(), far.detach()
            sync(); t1 = time.perf_counter(); s4 = t1 - tt; tt = t1; p4 = peak_mb(); reset_peak()
            step3(fbl, far)
            sync(); t1 = time.perf_counter(); s3 = t1 - tt; p3 = peak_mb()
        else:
            # Step 3
            with cast:
                if a.step4 == "keep":
                    fbl, far = translate()
                else:
                    with torch.no_grad():
                        fbl, far = translate()
            disp = step3(fbl, far)
            sync(); t1 = time.perf_counter(); s3 = t1 - tt; tt = t1; p3 = peak_mb(); reset_peak()
            # Step 4
            if a.step4 == "recompute":
                step4_by_view(disp)
            else:
                step4(fbl, far, disp)
            sync(); t1 = time.perf_counter(); s4 = t1 - tt; p4 = peak_mb()
        # The peak of each step over all iterations, warm-up included (as xstereo's bench).
        for k, v in enumerate((p1, p2, p3, p4)):
            if v is not None:
                step_peak[k] = max(step_peak[k], v)
        if it >= a.warmup:
            times.append(t1 - t0)
            for k, v in enumerate((s1, s2, s3, s4)):
                steps[k].append(v)
    A1 = torch.rand(1, 3, h, w, device=dev) * 2 - 1
    B1 = torch.rand(1, 3, h, w, device=dev) * 2 - 1
    inf = []
    reset_peak()
    with torch.inference_mode(), cast:
        for it in range(a.warmup + max(3, a.iters)):
            t0 = time.perf_counter()
            n = A1.shape[0]
            xab = F(torch.cat([A1, B1], 0))  # both views through F in one batch, as xstereo
            fb1, fa1 = GB(xab[:n], path(PB, A1)), GA(xab[n:], path(PA, B1))
            x = torch.cat([inorm(torch.cat([A1, fb1], 1)), inorm(torch.cat([fa1, B1], 1))], 1)
            d = Fn.interpolate(S(x)[0][:, 0:1], size=(h, w), mode="bilinear", align_corners=False) * w
            d.cpu()
            if it >= a.warmup:
                inf.append(time.perf_counter() - t0)
    # ru_maxrss alone would miss the steps' peaks: restarting the peak (reset_peak) restarts the
    # high-water mark getrusage reads too.
    infer_peak = peak_mb()
    med = lambda v: statistics.median(v) if v else None  # None for the iteration with --infer-only
    print(json.dumps({
        "impl": "pytorch-eager", "torch": torch.__version__,
        "iteration_s": med(times), "steps_s": {"d": med(steps[0]), "g": med(steps[1]), "smn": med(steps[2]), "aux": med(steps[3])},
        "infer_s": med(inf), "peak_rss_mb": max([resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, infer_peak or 0.0] + step_peak),
        "steps_peak_rss_mb": None if a.infer_only else dict(zip(("d", "g", "smn", "aux"), step_peak)),
        "infer_peak_rss_mb": infer_peak, "base_rss_mb": base_rss,
        "peak_gpu_mib": torch.cuda.max_memory_reserved() / 2**20 if dev.type == "cuda" else None,
        "size": f"{w}x{h}", "batch": a.batch, "threads": torch.get_num_threads(), "device": a.device, "iters": a.iters,
        "step4": a.step4, "g_backward": a.g_backward, "fake_a": a.fake_a, "fake_b": a.fake_b, "precision": a.precision, "upsample": a.upsample, "grey_nir": a.grey_nir,
        "colour_path": a.colour_path, "supervision": a.supervision, "nir_fit": a.nir_fit,
    }))


if __name__ == "__main__":
    main()
