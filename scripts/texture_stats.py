#!/usr/bin/env python3
"""How much texture VIS and NIR share: the README's check of the procedural scenes against real data.

Band-passes (difference of Gaussians, sigma 1 and 4 px, images 256 px wide) the grey VIS, the cubic
model's NIR and the real NIR of each view, and prints the medians over the views of corr(grey, NIR),
corr(cubic, NIR) and the R^2 of the NIR texture fitted linearly from the R, G, B textures.
Usage: texture_stats.py real [ALIGNED_DIR]    (pixel-aligned *_rgb.jpg / *_nir.jpg pairs)
       texture_stats.py proc SIMULATED_DIR    (xstereo simulate procedural output: left.png, left_nir.png)
"""
import glob, json, os, sys
from pathlib import Path
import cv2, numpy as np
HERE = Path(__file__).resolve().parent
SHARED = Path(os.environ.get('XSTEREO_SHARED_DATA', HERE.parent.parent / 'shared' / 'data'))
poly = json.load(open(SHARED / 'nir_poly3.json'))
def cubic(rgb):
    r,g,b = rgb[...,0],rgb[...,1],rgb[...,2]
    env = dict(r=r,g=g,b=b)
    out = np.zeros_like(r)
    for t,c in zip(poly['terms'], poly['coefficients']):
        out += c * (np.ones_like(r) if t=='1' else eval(t, {}, env))
    return np.clip(out,0,1)
def dog(x):
    return cv2.GaussianBlur(x,(0,0),1.0)-cv2.GaussianBlur(x,(0,0),4.0)
def stats(rgb, nir):
    grey = rgb.mean(-1)
    dn = dog(nir).ravel(); dg = dog(grey).ravel(); dc = dog(cubic(rgb)).ravel()
    X = np.stack([dog(rgb[...,c]).ravel() for c in range(3)],1)
    coef,*_ = np.linalg.lstsq(X, dn, rcond=None)
    r2 = 1 - ((dn - X@coef)**2).mean()/dn.var()
    return np.corrcoef(dg,dn)[0,1], np.corrcoef(dc,dn)[0,1], r2
def load(p, ch):
    im = cv2.imread(str(p), cv2.IMREAD_COLOR if ch==3 else cv2.IMREAD_GRAYSCALE).astype(np.float64)/255
    if ch==3: im = im[...,::-1]
    return im
res=[]
mode = sys.argv[1]
if mode=='real':
    for p in sorted(glob.glob(str(Path(sys.argv[2] if len(sys.argv) > 2 else SHARED / 'aligned_rgbnir' / 'epfl_country') / '*_rgb.jpg'))):
        rgb = load(p,3); nir = load(p.replace('_rgb.jpg','_nir.jpg'),1)
        s = 256/rgb.shape[1]
        rgb = cv2.resize(rgb,None,fx=s,fy=s,interpolation=cv2.INTER_AREA); nir=cv2.resize(nir,None,fx=s,fy=s,interpolation=cv2.INTER_AREA)
        res.append(stats(rgb,nir))
else:
    for d in sorted(Path(sys.argv[2]).iterdir()):
        rgb = load(d/'left.png',3); nir = load(d/'left_nir.png',1)
        res.append(stats(rgb,nir))
res=np.array(res)
print(mode, 'n=%d'%len(res), 'median corr(grey,nir)=%.3f corr(cubic,nir)=%.3f  R2(linear rgb->nir texture)=%.3f'%tuple(np.median(res,0)),
      ' mean: %.3f %.3f %.3f'%tuple(res.mean(0)))
