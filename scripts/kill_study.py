#!/usr/bin/env python3
"""What killing actors costs learning, judged on unseen seeds: for each training seed, one quiet
run and one run in which a random actor is SIGKILLed every 2 s for the first 30 s (the chaos
integration test's schedule), both `paper-simplified` with 2 actors and the same budget; then
both runs' checkpoints at the same updates (the middle and the last that both have) are
evaluated with `sitecrew eval` on the same unseen seeds. Prints one line per comparison and
writes every eval's JSON (with `run_seed`, `chaos`, `kills`, `checkpoint`) to --out.

    python3 scripts/kill_study.py [--bin target/release/sitecrew] [--seeds 11,12,13]
                                  [--minutes 0.6 | --updates 120] [--out kill_study.jsonl]

With `--minutes` the learning rate and the drive's σ bound anneal over wall time, so a run that
loses collection time to the kills reaches an update later in its schedule; with `--updates` both
runs anneal alike per update, and the comparison at equal updates is of what an update learns.
"""
import argparse
import glob
import json
import os
import random
import shutil
import signal
import subprocess
import tempfile
import time

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--bin", default="target/release/sitecrew")
p.add_argument("--seeds", default="11,12,13")
p.add_argument("--minutes", default="0.6")
p.add_argument("--updates", help="an update budget instead of --minutes")
p.add_argument("--episodes", default="100")
p.add_argument("--eval-seed", default="900000")
p.add_argument("--out", default="kill_study.jsonl")
a = p.parse_args()


def status(run_dir):
    out = subprocess.run([a.bin, "status", "--run", run_dir, "--json"], capture_output=True, text=True).stdout
    try:
        return json.loads(out)
    except ValueError:
        return None


def running(run_dir):
    return [x for x in (status(run_dir) or {}).get("actors", []) if x["state"] == "running"]


def train(run_dir, seed, chaos):
    budget = ["--updates", a.updates] if a.updates else ["--minutes", a.minutes]
    args = [a.bin, "train", "--scenario", "paper-simplified", "--actors", "2", *budget,
            "--run-dir", run_dir, "--seed", str(seed), "--checkpoint-every", "10"]
    child = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    kills = 0
    if chaos:
        while len(running(run_dir)) < 2:
            time.sleep(0.1)
        rng, start = random.Random(seed), time.time()
        while time.time() - start < 30:
            t0 = time.time()
            alive = running(run_dir)
            if alive:
                os.kill(rng.choice(alive)["pid"], signal.SIGKILL)
                kills += 1
            time.sleep(max(0.0, 2.0 - (time.time() - t0)))
    child.wait()
    return kills


def evaluate(checkpoint):
    out = subprocess.run([a.bin, "eval", "--checkpoint", checkpoint, "--episodes", a.episodes, "--seed",
                          a.eval_seed, "--json"], capture_output=True, text=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


root = tempfile.mkdtemp(prefix="sitecrew-kill-study-")
try:
    with open(a.out, "a") as out:
        for seed in [int(s) for s in a.seeds.split(",")]:
            dirs = {c: os.path.join(root, f"{'chaos' if c else 'quiet'}-{seed}") for c in (False, True)}
            kills = {c: train(dirs[c], seed, c) for c in (False, True)}
            names = [{os.path.basename(f) for f in glob.glob(dirs[c] + "/checkpoint-*.safetensors")} for c in (False, True)]
            both = sorted(names[0] & names[1])
            for name in sorted({both[len(both) // 2], both[-1]}) if both else []:
                learned = {}
                for c in (False, True):
                    for r in evaluate(os.path.join(dirs[c], name)):
                        r.update(run_seed=seed, chaos=c, kills=kills[c], checkpoint=name)
                        out.write(json.dumps(r) + "\n")
                        if r.get("policy") == "learned":
                            learned[c] = r
                def f(key, c):
                    v = learned[c].get(key)
                    return "-" if v is None else f"{v:.3f}"

                print(f"seed {seed} {name}: success quiet {f('success_rate', False)} chaos {f('success_rate', True)} "
                      f"({kills[True]} kills); makespan/oracle {f('makespan_ratio_to_oracle', False)} "
                      f"{f('makespan_ratio_to_oracle', True)}", flush=True)
finally:
    shutil.rmtree(root, ignore_errors=True)
