#!/usr/bin/env python3
"""Times scipy's eigsh on the same generalized problem pdcmatch solves, for `pdcmatch bench`.

Reads an OFF mesh, normalizes it as the reference (centre by the vertex mean, unit area), builds
the cotan Laplacian (denominator eps 1e-10) and lumped mass, and times
`eigsh(L + 1e-8 I, k, M=diag(m), sigma=1e-8)` as the reference's `laplacian_decomposition`.
Prints one JSON line. Needs numpy and scipy (`pip install numpy scipy`).
"""
import json
import sys
import time

import numpy as np
import scipy
import scipy.sparse as sp
from scipy.sparse.linalg import eigsh


def read_off(path):
    tokens = [t for line in open(path) for t in line.split("#")[0].split()]
    assert tokens[0].endswith("OFF")
    nv, nf = int(tokens[1]), int(tokens[2])
    pos = np.array(tokens[4:4 + 3 * nv], dtype=np.float64).reshape(nv, 3)
    body = tokens[4 + 3 * nv:]
    faces, i = [], 0
    for _ in range(nf):
        c = int(body[i])
        idx = [int(x) for x in body[i + 1:i + 1 + c]]
        faces += [[idx[0], idx[j], idx[j + 1]] for j in range(1, c - 1)]
        i += 1 + c
    return pos, np.array(faces, dtype=np.int64)


def cotan_and_mass(v, f):
    n = len(v)
    rows, cols, vals = [], [], []
    for corner in range(3):
        i, j, k = f[:, (corner + 1) % 3], f[:, (corner + 2) % 3], f[:, corner]
        a, b = v[i] - v[k], v[j] - v[k]
        w = 0.5 * np.einsum("ij,ij->i", a, b) / (np.linalg.norm(np.cross(a, b), axis=1) + 1e-10)
        rows += [i, j, i, j]
        cols += [i, j, j, i]
        vals += [w, w, -w, -w]
    L = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    m = np.zeros(n)
    for c in range(3):
        np.add.at(m, f[:, c], area / 3)
    m += 1e-8 * m.mean()
    return L, m


def main():
    path, k, repeats = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    v, f = read_off(path)
    v = v - v.mean(axis=0)
    _, m0 = cotan_and_mass(v, f)
    v = v / np.sqrt(m0.sum())
    L, m = cotan_and_mass(v, f)
    A = (L + 1e-8 * sp.identity(len(v))).tocsc()
    M = sp.diags(m).tocsc()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        evals, _ = eigsh(A, k=k, M=M, sigma=1e-8)
        times.append(time.perf_counter() - t)
    print(json.dumps({"scipy": scipy.__version__, "n": len(v), "k": k, "times_s": times,
                      "median_s": float(np.median(times)), "evals_1": float(np.sort(evals)[1])}))


if __name__ == "__main__":
    main()
