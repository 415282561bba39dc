#!/usr/bin/env python3
"""The PyTorch peer of `sitecrew bench learner`: the same PPO update, timed the same way.

Actor obs -> h -> h (ReLU) -> task logits [choices] + drive mean [drive], a state-independent
log_std; critic state -> h -> h -> 1. One update = `epochs` x `minibatches` steps of: the masked
categorical over the task choice and the clipped-action Gaussian over the drive (density inside
+-1, ln Phi beyond a bound), the clipped surrogate, an entropy bonus on the task choice, the
clipped Huber value loss, one backward, one global-norm clip (10) and one Adam step (lr 5e-4,
eps 1e-5) over both networks. The batch is uploaded once per update; the statistics are read back
once per update. One warm-up update, then `--runs` timed ones; prints one JSON line with the
median, like `sitecrew bench learner --json`.

    python3 scripts/torch_update.py --device cuda --hidden 256 --batch 65536
"""

import argparse
import json
import math
import statistics
import time

import torch


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cuda")
    p.add_argument("--obs", type=int, default=48)
    p.add_argument("--state", type=int, default=96)
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--choices", type=int, default=8)
    p.add_argument("--drive", type=int, default=2)
    p.add_argument("--batch", type=int, default=8192)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--runs", type=int, default=7)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    g = torch.Generator().manual_seed(1)

    def mlp(i, o):
        return torch.nn.Sequential(
            torch.nn.Linear(i, a.hidden), torch.nn.ReLU(),
            torch.nn.Linear(a.hidden, a.hidden), torch.nn.ReLU(),
            torch.nn.Linear(a.hidden, o),
        ).to(dev)

    actor, critic = mlp(a.obs, a.choices + a.drive), mlp(a.state, 1)
    log_std = torch.zeros(a.drive, device=dev, requires_grad=True)
    params = list(actor.parameters()) + list(critic.parameters()) + [log_std]
    opt = torch.optim.Adam(params, lr=5e-4, eps=1e-5)

    n = a.batch
    u = lambda *s: torch.rand(*s, generator=g) * 2 - 1
    host = {
        "obs": u(n, a.obs), "state": u(n, a.state), "drive": u(n, a.drive).clamp(-0.999, 0.999),
        "logp": torch.rand(n, generator=g) * -3 - 1, "adv": torch.randn(n, generator=g),
        "ret": torch.randn(n, generator=g), "old_v": torch.randn(n, generator=g),
        "mask": (torch.rand(n, a.choices, generator=g) > 0.25),
        "steered": (torch.rand(n, generator=g) > 0.33).float(),
    }
    host["mask"][:, -1] = True
    host["task"] = torch.multinomial(host["mask"].float(), 1, generator=g).squeeze(1)
    host["drive"][::7] = 1.0
    host["drive"][3::7] = -1.0
    clip, vclip, delta, beta = 0.2, 0.2, 10.0, 0.001

    def huber(e):
        return torch.nn.functional.huber_loss(e, torch.zeros_like(e), reduction="none", delta=delta)

    def update():
        b = {k: v.to(dev, non_blocking=True) for k, v in host.items()}
        mask_add = torch.where(b["mask"], 0.0, -1e9)
        acc = torch.zeros(4, device=dev)
        m = n // a.minibatches
        for _ in range(a.epochs):
            perm = torch.randperm(n, device=dev)
            for k in range(a.minibatches):
                idx = perm[k * m:(k + 1) * m]
                out = actor(b["obs"][idx])
                logits, mean = out[:, :a.choices] + mask_add[idx], out[:, a.choices:]
                lp = torch.log_softmax(logits, 1)
                logp_task = lp.gather(1, b["task"][idx, None]).squeeze(1)
                ent = -(lp.exp() * lp).sum(1)
                act, inv = b["drive"][idx], torch.exp(-log_std)
                dens = -0.5 * ((act - mean) * inv) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
                above = torch.special.log_ndtr((mean - 1.0) * inv)
                below = torch.special.log_ndtr((-mean - 1.0) * inv)
                lpd = torch.where(act >= 1.0, above, torch.where(act <= -1.0, below, dens)).sum(1)
                logratio = logp_task + lpd * b["steered"][idx] - b["logp"][idx]
                ratio = logratio.exp()
                adv = b["adv"][idx]
                pg = -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()
                v = critic(b["state"][idx]).squeeze(1)
                v0, r = b["old_v"][idx], b["ret"][idx]
                vl = torch.max(huber(r - v), huber(r - (v0 + (v - v0).clamp(-vclip, vclip)))).mean()
                loss = pg - beta * ent.mean() + vl
                opt.zero_grad(set_to_none=True)
                loss.backward()
                norm = torch.nn.utils.clip_grad_norm_(params, 10.0)
                opt.step()
                with torch.no_grad():
                    acc += torch.stack([pg.detach(), vl.detach(), ent.mean().detach(), norm])
        return acc.cpu()

    update()
    times = []
    for _ in range(a.runs):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        update()
        times.append((time.perf_counter() - t) * 1e3)
    p50 = statistics.median(times)
    print(json.dumps({
        "bench": "learner-torch", "device": str(dev),
        "adapter": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "torch": torch.__version__, "sample_passes_per_s": n * a.epochs / (p50 / 1e3),
        "update_ms_p50": p50, "update_ms_min": min(times), "update_ms_max": max(times),
        "runs": a.runs, "batch": n, "epochs": a.epochs, "minibatches": a.minibatches,
        "dims": [a.obs, a.state, a.hidden, a.choices, a.drive],
    }))


if __name__ == "__main__":
    main()
