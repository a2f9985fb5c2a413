#!/usr/bin/env python3
"""Compare `--model auto` with the oracle choice of model per pair.

Usage: scripts/model_choice.py AUTO.json MODEL_A.json MODEL_B.json [...]

Each file is an `pdcmatch eval --report` of the same pairs: one with `--model auto`, one per
shipped model. Prints, over the pairs: each model's mean error, the oracle's (per pair the
lower error of the single-model runs), auto's, auto's loss to the oracle in percent, how often
auto picked each model, and the seconds per pair of each run.
"""
import json
import sys


def load(path):
    with open(path) as f:
        r = json.load(f)
    pairs = {(p["target"], p["source"]): p for p in r["pairs"]}
    return r, pairs


def main(argv):
    if len(argv) < 3:
        sys.exit(__doc__)
    auto, auto_pairs = load(argv[0])
    models = [load(p) for p in argv[1:]]
    keys = list(auto_pairs)
    for r, pairs in models:
        missing = [k for k in keys if k not in pairs]
        if missing:
            sys.exit(f"{r.get('model')}: {len(missing)} of auto's pairs missing, e.g. {missing[0]}")
    mean = lambda xs: sum(xs) / len(xs)
    print(f"set {auto['set']}, {len(keys)} pairs")
    for r, pairs in models:
        e = [pairs[k]["mean_geodesic_error"] for k in keys]
        print(f"  {r['model']:<40} mean {mean(e):8.3f}   {r['seconds_per_pair']:.2f} s/pair")
    oracle = [min(pairs[k]["mean_geodesic_error"] for _, pairs in models) for k in keys]
    auto_e = [auto_pairs[k]["mean_geodesic_error"] for k in keys]
    loss = 100.0 * (mean(auto_e) / mean(oracle) - 1.0)
    print(f"  {'oracle (best model per pair)':<40} mean {mean(oracle):8.3f}")
    print(f"  {'auto':<40} mean {mean(auto_e):8.3f}   {auto['seconds_per_pair']:.2f} s/pair"
          f"   loss to oracle {loss:+.2f} %")
    picked = {}
    ran = 0
    for k in keys:
        m = auto_pairs[k].get("model") or "?"
        name = m.rsplit("-", 1)[0]
        picked[name] = picked.get(name, 0) + 1
        ran += len(auto_pairs[k].get("model_candidates", []))
    print("  auto picked: " + ", ".join(f"{n} {c}" for n, c in sorted(picked.items()))
          + f"; models run per pair: {ran / len(keys):.2f}")


if __name__ == "__main__":
    main(sys.argv[1:])
