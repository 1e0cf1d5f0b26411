#!/usr/bin/env bash
# Reference for `memory_train_steps_per_s` (cargo bench -p model): PyTorch on CPU training M as
# ours does, at the same sizes and thread count. One LSTM layer (PyTorch's fused nn.LSTM) on
# [z, a] (128 + 2 -> 256), a linear head to the next z's mean (as a change from z) and
# log-variance, paper eq. 6's KL to the next frame's Gaussian, AdamW; batch 32 x 32 steps.
#
#   bash model/bench/torch_lstm.sh [threads=2]
#
# Prints "torch_memory_train_steps_per_s S". The virtual environment (torch, numpy) is made once
# under $BENCH_VENV_DIR (default ~/.cache/ref-bench/torch), outside the repository.
set -euo pipefail
root=${BENCH_VENV_DIR:-$HOME/.cache/ref-bench}
venv=$root/torch
if [ ! -x "$venv/bin/python" ] || [ ! -f "$venv/.ready" ]; then
  mkdir -p "$root"
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip >/dev/null
  "$venv/bin/python" -m pip install -q torch numpy
  touch "$venv/.ready"
fi
exec "$venv/bin/python" - "${1:-2}" <<'PYEOF'
import sys, time
import torch, torch.nn as nn
threads = int(sys.argv[1])
torch.set_num_threads(threads)
torch.manual_seed(0)
batch, seq, latent, hidden = 32, 32, 128, 256
lstm = nn.LSTM(latent + 2, hidden, batch_first=True)
head = nn.Linear(hidden, 2 * latent)
opt = torch.optim.AdamW(list(lstm.parameters()) + list(head.parameters()), lr=1e-3, weight_decay=0.0)
r = lambda d: torch.rand(batch, seq, d) * 2 - 1
z, lv, a, nz, nlv = r(latent), r(latent), r(2), r(latent), r(latent)

def step():
    hs, _ = lstm(torch.cat([z, a], 2))
    out = head(hs)
    mu, logvar = z + out[..., :latent], out[..., latent:]
    kl = 0.5 * ((logvar - nlv).exp() + (mu - nz) ** 2 / nlv.exp() - (logvar - nlv) - 1)
    loss = kl.sum(-1).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()

step()
t, n = time.perf_counter(), 0
while n < 3 or time.perf_counter() - t < 3.0:
    step()
    n += 1
print(f"torch {torch.__version__} threads={torch.get_num_threads()}")
print(f"torch_memory_train_steps_per_s {n / (time.perf_counter() - t):.2f}")
PYEOF
