"""Look at one SynthRTI case: per test light PSNR of linear blending and superres (no priors),
and a figure of the test light where superres loses most (truth, both predictions, error maps).

    python benchmarks/diagnose_case.py Multi/Object1/material1    # writes /tmp/diag_<case>.png
"""
import sys, numpy as np, relume, matplotlib
matplotlib.use("Agg"); import matplotlib.pyplot as plt
from relume.color import to_srgb8
from relume.relight import fit
from relume.config import DEFAULTS
from relume.pipeline import predict_superres
from relume.metrics import psnr_srgb8
case = sys.argv[1]
d = f'/work/shared/data/synthrti/{case}/'
tr = relume.load(d + 'Dome'); te = relume.load(d + 'Test')
lin = fit(tr, 'linear').render(te.directions)
sr, info = predict_superres(tr, te.directions, DEFAULTS.with_overrides({"priors.enabled": False}),
                            workers=2)
print(info)
pl = [psnr_srgb8(p, g) for p, g in zip(lin, te.images)]
ps = [psnr_srgb8(p, g) for p, g in zip(sr, te.images)]
for i in range(te.n):
    print(te.names[i], round(np.degrees(np.arcsin(te.directions[i,2]))), round(pl[i],2), round(ps[i],2))
k = int(np.argmin(np.array(ps) - np.array(pl)))
fig, ax = plt.subplots(2, 3, figsize=(15, 10))
for a, (t, im) in zip(ax[0], [('truth', te.images[k]), (f'linear {pl[k]:.1f}', lin[k]), (f'superres-np {ps[k]:.1f}', sr[k])]):
    a.imshow(to_srgb8(im)); a.set_title(t); a.axis('off')
ax[1,0].imshow(np.abs(to_srgb8(lin[k]).astype(float)-to_srgb8(te.images[k])).mean(-1), vmax=60); ax[1,0].set_title('|lin err|')
ax[1,1].imshow(np.abs(to_srgb8(sr[k]).astype(float)-to_srgb8(te.images[k])).mean(-1), vmax=60); ax[1,1].set_title('|sr err|')
ax[1,2].imshow(np.abs(to_srgb8(sr[k]).astype(float)-to_srgb8(lin[k])).mean(-1), vmax=60); ax[1,2].set_title('|sr - lin|')
fig.tight_layout(); fig.savefig('/tmp/diag_%s.png' % case.replace('/','_'), dpi=70)
