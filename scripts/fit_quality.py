#!/usr/bin/env python3
"""Fits the pair-quality weights (src/quality.rs, QualityWeights::default) by logistic regression.

Usage: scripts/fit_quality.py REPORT.json [REPORT.json ...] [--threshold 10]
       scripts/fit_quality.py --weights B,W1,W2,W3 REPORT.json [...]   (score reports with
       given weights instead of fitting: the same formula as src/quality.rs)

Each REPORT is a `pdcmatch eval --report` JSON whose per-pair records carry `quality`
(`mean_confidence`, `coverage`, `orthogonality_residual`) and `mean_geodesic_error` (x100).
A pair is good when its error is at most --threshold. Prints the weights (bias, mean_confidence,
coverage, orthogonality_residual), the training AUROC of the fitted score for "bad" pairs and the
class counts. Pure Python (Newton's method with a small ridge), so it runs anywhere.
"""
import json
import math
import sys

FEATURES = ("mean_confidence", "coverage", "orthogonality_residual")


def load(paths):
    rows = []
    for path in paths:
        with open(path) as f:
            report = json.load(f)
        for pair in report["pairs"]:
            q = pair.get("quality")
            err = pair.get("mean_geodesic_error")
            if q is None or err is None:
                continue
            rows.append(([1.0] + [float(q[k]) for k in FEATURES], float(err), path))
    return rows


def solve(a, b):
    """Solves a x = b (small dense, Gaussian elimination with partial pivoting)."""
    n = len(b)
    m = [row[:] + [b[i]] for i, row in enumerate(a)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(m[r][c]))
        m[c], m[p] = m[p], m[c]
        for r in range(n):
            if r != c and m[c][c] != 0.0:
                f = m[r][c] / m[c][c]
                for k in range(c, n + 1):
                    m[r][k] -= f * m[c][k]
    return [m[i][n] / m[i][i] for i in range(n)]


def fit(xs, ys, ridge=1e-3, iters=50):
    w = [0.0] * len(xs[0])
    for _ in range(iters):
        grad = [ridge * wi for wi in w]
        hess = [[ridge if i == j else 0.0 for j in range(len(w))] for i in range(len(w))]
        for x, y in zip(xs, ys):
            z = sum(wi * xi for wi, xi in zip(w, x))
            p = 1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, z))))
            for i in range(len(w)):
                grad[i] += (p - y) * x[i]
                for j in range(len(w)):
                    hess[i][j] += p * (1.0 - p) * x[i] * x[j]
        step = solve(hess, grad)
        w = [wi - si for wi, si in zip(w, step)]
        if max(abs(s) for s in step) < 1e-9:
            break
    return w


def auroc(scores, positives):
    """P(score of a positive > score of a negative), ties counted half."""
    pos = [s for s, p in zip(scores, positives) if p]
    neg = [s for s, p in zip(scores, positives) if not p]
    if not pos or not neg:
        return float("nan")
    wins = sum((1.0 if a > b else 0.5 if a == b else 0.0) for a in pos for b in neg)
    return wins / (len(pos) * len(neg))


def main():
    args = sys.argv[1:]
    threshold = 10.0
    if "--threshold" in args:
        i = args.index("--threshold")
        threshold = float(args[i + 1])
        del args[i : i + 2]
    given = None
    if "--weights" in args:
        i = args.index("--weights")
        given = [float(v) for v in args[i + 1].split(",")]
        del args[i : i + 2]
    rows = load(args)
    if not rows:
        sys.exit("no pairs with quality and error in the reports")
    xs = [r[0] for r in rows]
    ys = [1.0 if r[1] <= threshold else 0.0 for r in rows]
    w = given if given else fit(xs, ys)
    scores = [1.0 / (1.0 + math.exp(-sum(a * b for a, b in zip(w, x)))) for x in xs]
    bad = [y == 0.0 for y in ys]
    print(json.dumps({
        "weights": dict(zip(("bias",) + FEATURES, w)),
        "n_good": int(sum(ys)),
        "n_bad": len(ys) - int(sum(ys)),
        "threshold": threshold,
        "auroc_bad_by_low_score": auroc([-s for s in scores], bad),
    }, indent=2))


if __name__ == "__main__":
    main()
