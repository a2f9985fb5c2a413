#!/usr/bin/env python3
"""The error floor a set's ground truth imposes on any point map (stdlib only).

A set's truth `corres/<name>.vts` sends landmark k to a vertex of each shape; where several
landmarks land on one vertex of Y (FAUST_a: 6,890 template points on ~5-6k vertices), no map
can send that vertex to all their X vertices. This oracle sends each such vertex of Y to the
one among its landmarks' X vertices with the smallest summed distance to them, and reports the
mean error over all landmarks of all ordered non-self pairs, x100, with Euclidean distance after
scaling each shape to unit area (a lower bound proxy for the geodesic error the harness reports).

    python3 scripts/truth_floor.py ../shared/data FAUST_a tr_reg_080,tr_reg_081,tr_reg_082,tr_reg_083
"""
import math
import sys
from collections import defaultdict


def load(data, set_name, name):
    tokens = open(f"{data}/{set_name}/off/{name}.off").read().split()
    nv, nf = int(tokens[1]), int(tokens[2])
    at = 4
    pts = [tuple(float(t) for t in tokens[at + 3 * j:at + 3 * j + 3]) for j in range(nv)]
    at += 3 * nv
    area = 0.0
    for _ in range(nf):
        a, b, c = (pts[int(t)] for t in tokens[at + 1:at + 4])
        at += 4
        u = [b[i] - a[i] for i in range(3)]
        v = [c[i] - a[i] for i in range(3)]
        x = (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
        area += 0.5 * math.sqrt(sum(t * t for t in x))
    s = 1.0 / math.sqrt(area)
    pts = [(p[0] * s, p[1] * s, p[2] * s) for p in pts]
    vts = [int(l) - 1 for l in open(f"{data}/{set_name}/corres/{name}.vts").read().split()]
    return pts, vts


def main():
    data, set_name, names = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
    shapes = {n: load(data, set_name, n) for n in names}
    total, count = 0.0, 0
    for x in names:
        for y in names:
            if x == y:
                continue
            px, vx = shapes[x]
            _, vy = shapes[y]
            groups = defaultdict(list)
            for k, v in enumerate(vy):
                groups[v].append(k)
            for ks in groups.values():
                best = min(
                    (vx[k] for k in ks),
                    key=lambda c: sum(math.dist(px[c], px[vx[k]]) for k in ks),
                )
                total += sum(math.dist(px[best], px[vx[k]]) for k in ks)
                count += len(ks)
    print(f"{set_name}: oracle floor x100 {100 * total / count:.3f} "
          f"({len(names) * (len(names) - 1)} non-self pairs, Euclidean, unit area)")


if __name__ == "__main__":
    main()
