#!/usr/bin/env python3
"""Load benchmark for a running `pdcmatch serve` (loopback only; stdlib only).

Uploads a template once (`POST /v1/meshes`, content-addressed id, prepared and cached on the
server), then for `--seconds` sends `POST /v1/match` requests from `--concurrency` threads, each
with a scan uploaded inline as JSON and the template by id. Prints sustained pairs/s, latency
p50/p90/p99, status counts and the server's peak RSS (VmHWM of `--pid`, if given).

    pdcmatch serve --bind 127.0.0.1:8080 &
    python3 scripts/load_test.py --template ../shared/data/FAUST_r/off/tr_reg_080.off \
        --scans ../shared/data/FAUST_r/off/tr_reg_08[1-9].off --seconds 60 --concurrency 2 --pid $!
"""
import argparse
import json
import statistics
import threading
import time
import urllib.error
import urllib.request


def read_off(path):
    tokens = [t for line in open(path) for t in line.split("#")[0].split()]
    nv, nf = int(tokens[1]), int(tokens[2])
    verts = [[float(x) for x in tokens[4 + 3 * i:7 + 3 * i]] for i in range(nv)]
    body, faces, i = tokens[4 + 3 * nv:], [], 0
    for _ in range(nf):
        c = int(body[i])
        idx = [int(x) for x in body[i + 1:i + 1 + c]]
        faces += [[idx[0], idx[j], idx[j + 1]] for j in range(1, c - 1)]
        i += 1 + c
    return {"vertices": verts, "faces": faces}


def post(url, body, content_type):
    req = urllib.request.Request(url, data=body, headers={"content-type": content_type}, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=600) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def peak_rss_mib(pid):
    if not pid:
        return None
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", default="http://127.0.0.1:8080")
    ap.add_argument("--template", required=True)
    ap.add_argument("--scans", nargs="+", required=True)
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--concurrency", type=int, default=2)
    ap.add_argument("--pid", type=int, default=0)
    a = ap.parse_args()
    assert a.base.startswith(("http://127.", "http://localhost", "http://[::1]")), "loopback only"

    status, body = post(f"{a.base}/v1/meshes", open(a.template, "rb").read(), "application/octet-stream")
    mesh_id = json.loads(body)["mesh_id"]
    while json.loads(urllib.request.urlopen(f"{a.base}/v1/meshes/{mesh_id}").read())["status"] != "ready":
        time.sleep(0.2)
    scans = [json.dumps({"source": read_off(p), "target": {"mesh_id": mesh_id},
                         "options": {"return": ["map", "confidence"]}}).encode() for p in a.scans]

    latencies, statuses, stage_totals, lock = [], {}, [], threading.Lock()
    deadline = time.time() + a.seconds

    def worker(w):
        i = w
        while time.time() < deadline:
            t = time.perf_counter()
            s, b = post(f"{a.base}/v1/match", scans[i % len(scans)], "application/json")
            dt = time.perf_counter() - t
            with lock:
                statuses[s] = statuses.get(s, 0) + 1
                if s == 200:
                    latencies.append(dt)
                    stage_totals.append(json.loads(b)["timings_ms"].get("total", float("nan")) / 1e3)
            if s == 503:
                time.sleep(0.1)
            i += a.concurrency

    t0 = time.time()
    threads = [threading.Thread(target=worker, args=(w,)) for w in range(a.concurrency)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.time() - t0
    q = statistics.quantiles(latencies, n=100) if len(latencies) >= 2 else [float("nan")] * 99
    print(json.dumps({
        "pairs": len(latencies), "seconds": round(wall, 1), "pairs_per_s": round(len(latencies) / wall, 3),
        "p50_s": round(q[49], 3), "p90_s": round(q[89], 3), "p99_s": round(q[98], 3),
        "server_side_total_median_s": round(statistics.median(stage_totals), 3) if stage_totals else None,
        "statuses": statuses, "server_peak_rss_mib": peak_rss_mib(a.pid),
    }))


if __name__ == "__main__":
    main()
