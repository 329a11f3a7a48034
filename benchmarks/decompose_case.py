"""Where does superres gain or lose against linear blending on one SynthRTI case?

Synthesises the dense corners the 20 test lights need and renders them four ways: the
reconstructed ``D`` (shadow reasoning, paper 6.1) or barycentric ``D``, each plus the upsampled
``H`` (flow, with the trust map) or barycentric ``H``. ``Db+Hb`` is plain blending; the other
rows isolate the shadow part and the highlight part. Prints PSNR / PSNR-highlights /
PSNR-shadow-edges per variant and the per-image loss of each part, and writes
``/tmp/exp/decomp_<case>.png`` (the test light where each part loses most).

    python benchmarks/decompose_case.py Multi/Object2/material7
"""
import os
os.makedirs('/tmp/exp', exist_ok=True)
import sys, time, numpy as np, relume
from relume.relight import fit
from relume.config import Config
from relume.executor import executor_from_config
from relume.sphere import barycentric_weights
from relume.blurred_shadows import blurred_shadow
from relume.reconstruction import interpolate, reconstruct
from relume import evaluate as ev
case = sys.argv[1]
d = f'/work/shared/data/synthrti/{case}/'
tr = relume.load(d + 'Dome'); te = relume.load(d + 'Test')
cfg = Config()
t0=time.time()
with executor_from_config(cfg.execution, workers=2) as executor:
    model = relume.fit(tr, 'superres', config=cfg, executor=executor)
maps = model.maps
print("prep", time.time()-t0, "trust", None if maps.flow_trust is None else float(maps.flow_trust.mean()))
peak = float(np.percentile(te.images, 99.9))
hl = ev.highlight_regions(te.images, tr); se = ev.shadow_edge_regions(tr, te.directions)
sbar = model.sbar_measured
corners, weights = barycentric_weights(model.triangulation, te.directions)
needed = sorted(set(int(k) for k in corners[weights > 1e-6].ravel()))
n = tr.n
comp = {}
for k in needed:
    if k < n:
        comp[k] = dict(Dr=model.diffuse[k], Db=model.diffuse[k], Hf=maps.highlight[k], Hb=maps.highlight[k]); continue
    tri, w = maps.triangle[k], maps.weights[k]
    keep = w > 1e-6; c = tri[keep]; ww = w[keep] / w[keep].sum()
    sk = blurred_shadow(maps, k, neighbours=cfg.synthesis.shadow_blur_neighbours)
    reco = reconstruct(maps.directions[k], tri, w, sk, sbar, model.diffuse, maps.directions[:n])
    highlights = {int(j): maps.highlight[int(j)] for j in c}
    comp[k] = dict(Dr=reco.image, Db=interpolate(model.diffuse, c, ww), Hf=np.asarray(maps.highlight[k]),
                   Hb=interpolate(highlights, c, ww))
def render(dk, hk):
    parts = {k: v[dk] + v[hk] for k, v in comp.items()}
    return np.stack([interpolate(parts, idx, w) for idx, w in zip(corners, weights)])
lin = fit(tr, 'linear').render(te.directions)
f = lambda r: ' '.join(f"{r[k] if r[k] is not None else float('nan'):6.2f}" for k in ('psnr','psnr_highlights','psnr_shadow_edges'))
print(f"{'linear':10s}", f(ev.score_method(lin, te, peak, hl, se, False)))
for dk in ('Dr','Db'):
    for hk in ('Hf','Hb'):
        print(f"{dk}+{hk:7s}", f(ev.score_method(render(dk, hk), te, peak, hl, se, False)), flush=True)
import matplotlib; matplotlib.use('Agg'); import matplotlib.pyplot as plt
from relume.color import to_srgb8
from relume.metrics import psnr_srgb8
A = render('Dr','Hb'); B = render('Db','Hf'); L = render('Db','Hb')
pa = np.array([psnr_srgb8(p,g) for p,g in zip(A, te.images)]); pb = np.array([psnr_srgb8(p,g) for p,g in zip(B, te.images)]); pl = np.array([psnr_srgb8(p,g) for p,g in zip(L, te.images)])
print('D loss per image', np.round(pa-pl,2)); print('H loss per image', np.round(pb-pl,2))
fig, ax = plt.subplots(2, 4, figsize=(20, 10))
for row, (P, pp) in enumerate([(A, pa), (B, pb)]):
    k = int(np.argmin(pp - pl))
    err = lambda x: np.abs(to_srgb8(x).astype(float) - to_srgb8(te.images[k])).mean(-1)
    ax[row,0].imshow(to_srgb8(te.images[k])); ax[row,0].set_title(f'truth {te.names[k]}')
    ax[row,1].imshow(to_srgb8(P[k])); ax[row,1].set_title(['Dreco+Hbary','Dbary+Hflow'][row] + f' {pp[k]:.1f}')
    ax[row,2].imshow(err(P[k]), vmax=60); ax[row,2].set_title('err')
    ax[row,3].imshow(err(L[k]), vmax=60); ax[row,3].set_title(f'err linear-ish {pl[k]:.1f}')
fig.tight_layout(); fig.savefig('/tmp/exp/decomp_%s.png' % case.replace('/','_'), dpi=60)
