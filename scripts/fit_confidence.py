#!/usr/bin/env python3
"""Fits the per-vertex confidence weights (src/pdc/confidence.rs, ConfidenceWeights::default).

Usage: scripts/fit_confidence.py [--features a,b,..] [--stride N] SIGNALS.csv [...]
       scripts/fit_confidence.py --weights B,W1,..,W8 SIGNALS.csv [...]   (score with given
       weights instead of fitting: the same formula as src/pdc/confidence.rs)

Each SIGNALS.csv is what `pdcmatch eval --confidence-signals FILE` writes: one line per scored
landmark, `source,target,landmark,error,<signals>`. A landmark is positive when its error is
below 0.05 (eval's confidence AUROC criterion). Fit only on training pairs (FAUST_r tr_reg_000..079,
SCAPE mesh000..050), never on test pairs. Self pairs (source == target) are skipped.
--features keeps only the named signals (the others get weight 0); --stride N fits on every
N-th landmark (Newton's method with a small ridge: numpy when it is installed, else pure Python,
so it runs anywhere). --cv also prints, per file, the AUROC of weights fitted on the other
files only (leave one file out): the way to choose --features without looking at test pairs.
Prints the weights in signal order, and per file and pooled: the AUROC of the fitted score,
of the posterior alone, and of each signal alone.
"""
import math
import sys

POSITIVE_BELOW = 0.05


def load(paths):
    names, rows = None, []
    for path in paths:
        with open(path) as f:
            header = f.readline().strip().split(",")
            if names is None:
                names = header[4:]
            elif header[4:] != names:
                sys.exit(f"{path}: signal columns differ from the first file's")
            for line in f:
                parts = line.strip().split(",")
                if len(parts) != len(header) or parts[0] == parts[1]:
                    continue
                rows.append((path, float(parts[3]) < POSITIVE_BELOW, [float(v) for v in parts[4:]]))
    return names, rows


def auroc(scores, labels):
    """Mann-Whitney AUROC with ties counted half (higher score = positive)."""
    order = sorted(range(len(scores)), key=lambda i: scores[i])
    n_pos = sum(labels)
    n_neg = len(labels) - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    rank_sum, i = 0.0, 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and scores[order[j + 1]] == scores[order[i]]:
            j += 1
        mid = (i + j) / 2.0 + 1.0
        rank_sum += mid * sum(1 for k in range(i, j + 1) if labels[order[k]])
        i = j + 1
    return (rank_sum - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg)


def solve(a, b):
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


def fit(xs, ys, ridge=1e-2, iters=25):
    try:
        import numpy as np
    except ImportError:
        return fit_python(xs, ys, ridge, iters)
    x, y = np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)
    w = np.zeros(x.shape[1])
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(x @ w, -50.0, 50.0)))
        grad = x.T @ (p - y) + ridge * w
        hess = (x * (p * (1.0 - p))[:, None]).T @ x + ridge * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return [float(v) for v in w]


def fit_python(xs, ys, ridge, iters):
    d = len(xs[0])
    w = [0.0] * d
    for _ in range(iters):
        grad = [ridge * wi for wi in w]
        hess = [[ridge if i == j else 0.0 for j in range(d)] for i in range(d)]
        for x, y in zip(xs, ys):
            z = sum(wi * xi for wi, xi in zip(w, x))
            p = 1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, z))))
            g, h = p - y, p * (1.0 - p)
            for i in range(d):
                grad[i] += g * x[i]
                hi = hess[i]
                hxi = h * x[i]
                for j in range(i, d):
                    hi[j] += hxi * x[j]
        for i in range(d):
            for j in range(i):
                hess[i][j] = hess[j][i]
        step = solve(hess, grad)
        w = [wi - si for wi, si in zip(w, step)]
        if max(abs(s) for s in step) < 1e-8:
            break
    return w


def score(weights, signals):
    z = weights[0] + sum(w * s for w, s in zip(weights[1:], signals))
    return 1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, z))))


def main(argv):
    weights, keep, stride, paths, cv = None, None, 1, [], False
    it = iter(argv)
    for a in it:
        if a == "--cv":
            cv = True
        elif a == "--weights":
            weights = [float(v) for v in next(it).split(",")]
        elif a == "--features":
            keep = next(it).split(",")
        elif a == "--stride":
            stride = int(next(it))
        else:
            paths.append(a)
    if not paths:
        sys.exit(__doc__)
    names, rows = load(paths)
    use = [i for i, n in enumerate(names) if keep is None or n in keep]

    def fitted(train):
        sample = train[::stride]
        xs = [[1.0] + [r[2][i] for i in use] for r in sample]
        ys = [1.0 if r[1] else 0.0 for r in sample]
        w = fit(xs, ys)
        out = [w[0]] + [0.0] * len(names)
        for k, i in enumerate(use):
            out[1 + i] = w[1 + k]
        return out

    if cv and weights is None and len(paths) > 1:
        scores = []
        for held in paths:
            w = fitted([r for r in rows if r[0] != held])
            rs = [r for r in rows if r[0] == held]
            scores.append(auroc([score(w, r[2]) for r in rs], [r[1] for r in rs]))
            print(f"leave out {held}: AUROC {scores[-1]:.4f}")
        print(f"leave-one-file-out mean AUROC {sum(scores) / len(scores):.4f}")
    if weights is None:
        weights = fitted(rows)
        print("weights (bias, " + ", ".join(names) + "):")
        print(",".join(f"{v:.4g}" for v in weights))
    elif len(weights) != len(names) + 1:
        sys.exit(f"--weights needs {len(names) + 1} values (bias and {', '.join(names)})")
    groups = {p: [r for r in rows if r[0] == p] for p in paths}
    if len(paths) > 1:
        groups["pooled"] = rows
    for label, rs in groups.items():
        labels = [r[1] for r in rs]
        fitted = auroc([score(weights, r[2]) for r in rs], labels)
        single = ", ".join(
            f"{n} {auroc([r[2][i] for r in rs], labels):.3f}" for i, n in enumerate(names)
        )
        pos = sum(labels)
        print(f"{label}: {len(rs)} landmarks ({pos} positive): fitted AUROC {fitted:.4f}; alone: {single}")


if __name__ == "__main__":
    main(sys.argv[1:])
