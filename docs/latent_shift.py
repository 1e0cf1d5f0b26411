#!/usr/bin/env python3
"""How far Town02's latents lie from Town01's, per weather (docs/experiments.md, "Five seeds at
64 directions").

    python3 docs/latent_shift.py TOWN01_LATENTS TOWN01_DATA TOWN02_LATENTS TOWN02_DATA

The latents are `model encode --out` directories, the data the `model collect --out` directories
they were encoded from (their weather.npy says each frame's weather). Distances are between mean
latents, in Town01's per-dimension standard deviations, root mean square over z's dimensions.
Plain Python (the machines here have no NumPy).
"""
import array, json, math, sys, os

def npy(path):
    b = open(path, 'rb').read()
    hl = int.from_bytes(b[8:10], 'little'); hdr = b[10:10+hl].decode()
    data = b[10+hl:]
    if "'<f4'" in hdr: a = array.array('f'); a.frombytes(data)
    elif "'<u1'" in hdr or "'|u1'" in hdr: a = array.array('B'); a.frombytes(data)
    elif "'<u4'" in hdr: a = array.array('I'); a.frombytes(data)
    elif "'<i4'" in hdr: a = array.array('i'); a.frombytes(data)
    elif "'<u2'" in hdr: a = array.array('H'); a.frombytes(data)
    else: raise SystemExit(hdr)
    return a, hdr

def load(lat, data):
    global dim
    m = json.load(open(os.path.join(lat, 'manifest.json')))
    dim = next(a['row_shape'][0] for a in m['arrays'] if a['name'] == 'mu')
    rows = {}
    for sh in m['shards']:
        mu, _ = npy(os.path.join(lat, sh['name'] + '.mu.npy'))
        w, h = npy(os.path.join(data, sh['name'] + '.weather.npy'))
        n = sh['rows']
        if len(w) != n: raise SystemExit(f"weather rows {len(w)} != {n}: {h}")
        for i in range(n):
            rows.setdefault(w[i], []).append(mu[i*dim:(i+1)*dim])
    return rows

t1 = load(sys.argv[1], sys.argv[2]); t2 = load(sys.argv[3], sys.argv[4])
allz = [z for v in t1.values() for z in v]
n = len(allz)
mean = [sum(z[d] for z in allz)/n for d in range(dim)]
sd = [math.sqrt(sum((z[d]-mean[d])**2 for z in allz)/n) for d in range(dim)]
def gmean(v): return [sum(z[d] for z in v)/len(v) for d in range(dim)]
def dist(a, b): return math.sqrt(sum(((a[d]-b[d])/sd[d])**2 for d in range(dim))/dim)
m1 = {w: gmean(v) for w, v in t1.items()}
m2 = {w: gmean(v) for w, v in t2.items()}
names = {1:'ClearNoon',3:'WetNoon',6:'HardRainNoon',8:'ClearSunset',4:'WetCloudyNoon',14:'SoftRainSunset'}
print('| Town02 weather | frames | from Town01 same weather | from Town01 nearest weather | from Town01 all |')
for w in sorted(m2):
    near = min(m1, key=lambda u: dist(m2[w], m1[u]))
    same = f"{dist(m2[w], m1[w]):.3f}" if w in m1 else '-'
    print(f"| {names.get(w,w)} | {len(t2[w])} | {same} | {dist(m2[w], m1[near]):.3f} ({names[near]}) | {dist(m2[w], mean):.3f} |")
print('Town01 weathers from each other:')
for w in sorted(m1):
    print(names[w], ' '.join(f"{names[u]} {dist(m1[w], m1[u]):.3f}" for u in sorted(m1) if u != w))
# Each Town02 frame's distance from Town01's centre, per weather (how far out the frames lie).
print('| weather | Town01 frames: median rms z-score | Town02 frames |')
def rms(z): return math.sqrt(sum(((z[d]-mean[d])/sd[d])**2 for d in range(dim))/dim)
for w in sorted(set(m1)|set(m2)):
    def med(v):
        s = sorted(rms(z) for z in v); return s[len(s)//2] if s else float('nan')
    print(f"| {names[w]} | {med(t1.get(w, [])):.3f} | {med(t2.get(w, [])):.3f} |")

# How much of each shift the span of Town01's weather-mean differences holds (z's own units,
# as the weather-blind subspace measures them; it does the same on [z, h]).
def sub(a, b): return [x - y for x, y in zip(a, b)]
def dot(a, b): return sum(x * y for x, y in zip(a, b))
basis = []
ws1 = sorted(m1)
for w in ws1[1:]:
    r = sub(m1[w], m1[ws1[0]])
    for _ in range(2):
        for q in basis:
            c = dot(r, q); r = [x - c * y for x, y in zip(r, q)]
    n = math.sqrt(dot(r, r))
    if n > 0: basis.append([x / n for x in r])
def share(d):
    return sum(dot(d, q) ** 2 for q in basis) / dot(d, d)
print(f"| Town02 weather | share of its shift from Town02 ClearNoon in Town01's weather span | of its shift from Town01 same weather |")
for w in sorted(m2):
    a = f"{share(sub(m2[w], m2[1])):.3f}" if w != 1 and 1 in m2 else '-'
    b = f"{share(sub(m2[w], m1[w])):.3f}" if w in m1 else '-'
    print(f"| {names.get(w,w)} | {a} | {b} |")
for w in ws1[1:]:
    print(f"Town01 {names[w]} from Town01 {names[ws1[0]]}: {share(sub(m1[w], m1[ws1[0]])):.3f} (1 by construction)")
