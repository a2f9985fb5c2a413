#!/usr/bin/env python3
"""Load benchmark for a running `pdcmatch serve` (loopback only; stdlib only).

Uploads a template once (`POST /v1/meshes`, content-addressed id, prepared and cached on the
server), then for `--seconds` sends `POST /v1/match` requests from `--concurrency` threads, each
with a scan uploaded inline as JSON and the template by id. Prints sustained pairs/s, latency
p50/p90/p99, status counts and the server's peak RSS (VmHWM of `--pid`, if given).

`--fresh` makes every request's scan new to the server (its first vertex moved by a unique
relative 1e-9, so its content key differs and the scan is prepared, not found in the cache);
without it the `--scans` repeat and are prepared once each.

Several `--base` URLs (replicas sharing one Redis) take the requests in turn. `--jobs` sends
`POST /v1/jobs` and polls the job instead (the shared queue's path; latency is submit to final
state). With a shared backend it also prints, from the replicas' `/metrics`, each Redis operation's
count per pair and mean and p99 (bucket bound) round trip, the same for the summed state time of
one request by route (and of one queued job's run), and the state time per pair.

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
    ap.add_argument("--base", action="append", help="replica URL (repeat for several)")
    ap.add_argument("--jobs", action="store_true", help="POST /v1/jobs and poll, not /v1/match")
    ap.add_argument("--template", required=True)
    ap.add_argument("--scans", nargs="+", required=True)
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--concurrency", type=int, default=2)
    ap.add_argument("--pid", type=int, default=0)
    ap.add_argument("--fresh", action="store_true",
                    help="every request a scan the server has not seen (no scan cache hits)")
    a = ap.parse_args()
    bases = a.base or ["http://127.0.0.1:8080"]
    for b in bases:
        assert b.startswith(("http://127.", "http://localhost", "http://[::1]")), "loopback only"

    status, body = post(f"{bases[0]}/v1/meshes", open(a.template, "rb").read(), "application/octet-stream")
    mesh_id = json.loads(body)["mesh_id"]
    while json.loads(urllib.request.urlopen(f"{bases[0]}/v1/meshes/{mesh_id}").read())["status"] != "ready":
        time.sleep(0.2)
    before = [backend_stats(b) for b in bases]
    latencies, statuses, stage_totals, lock = [], {}, [], threading.Lock()
    sources = [read_off(p) for p in a.scans]
    counter = iter(range(1, 1 << 62))

    def body_for(i):
        source = sources[i % len(sources)]
        if a.fresh:
            with lock:
                n = next(counter)
            v0 = source["vertices"][0]
            source = {"vertices": [[v0[0] * (1 + 1e-9 * n) + 1e-12 * n, v0[1], v0[2]]]
                      + source["vertices"][1:], "faces": source["faces"]}
        return json.dumps({"source": source, "target": {"mesh_id": mesh_id},
                           "options": {"return": ["map", "confidence"]}}).encode()

    scans = None if a.fresh else [body_for(i) for i in range(len(sources))]

    deadline = time.time() + a.seconds

    def worker(w):
        i = w
        while time.time() < deadline:
            base = bases[i % len(bases)]
            body = body_for(i) if a.fresh else scans[i % len(scans)]
            t = time.perf_counter()
            if a.jobs:
                s, b = run_job(base, body)
            else:
                s, b = post(f"{base}/v1/match", body, "application/json")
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
    state = state_report([backend_stats(b) for b in bases], before, len(latencies))
    print(json.dumps({
        "replicas": len(bases), "mode": "jobs" if a.jobs else "match", "fresh_scans": a.fresh,
        "pairs": len(latencies), "seconds": round(wall, 1), "pairs_per_s": round(len(latencies) / wall, 3),
        "p50_s": round(q[49], 3), "p90_s": round(q[89], 3), "p99_s": round(q[98], 3),
        "server_side_total_median_s": round(statistics.median(stage_totals), 3) if stage_totals else None,
        "statuses": statuses, "server_peak_rss_mib": peak_rss_mib(a.pid),
        **state,
    }))


def run_job(base, body):
    """Submits a job and polls it to its final state: (200, result) or (status, problem)."""
    s, b = post(f"{base}/v1/jobs", body, "application/json")
    if s not in (200, 202):
        return s, b
    job = json.loads(b)["id"]
    while True:
        time.sleep(0.02)
        with urllib.request.urlopen(f"{base}/v1/jobs/{job}", timeout=60) as r:
            v = json.loads(r.read())
        if v["status"] == "succeeded":
            return 200, json.dumps(v["result"]).encode()
        if v["status"] in ("failed", "cancelled"):
            return 500, json.dumps(v).encode()


OP_METRIC = "pdcmatch_backend_request_duration_seconds"  # one observation per Redis call, by op
PATH_METRIC = "pdcmatch_backend_state_seconds"  # summed calls of one request (route) or job run


def backend_stats(base):
    """{(metric, label): {"count": n, "sum": s, "buckets": {le: cumulative}}} from /metrics."""
    out = {}
    text = urllib.request.urlopen(f"{base}/metrics", timeout=10).read().decode()
    for line in text.splitlines():
        metric = next((m for m in (OP_METRIC, PATH_METRIC) if line.startswith(m + "_")), None)
        if metric is None or "{" not in line:
            continue
        name, rest = line.split("{", 1)
        labels, value = rest.rsplit("} ", 1)
        kv = dict(p.split("=", 1) for p in labels.split(","))
        label = kv.get("op" if metric == OP_METRIC else "path", "").strip('"')
        d = out.setdefault((metric, label), {"count": 0.0, "sum": 0.0, "buckets": {}})
        if name.endswith("_count"):
            d["count"] += float(value)
        elif name.endswith("_sum"):
            d["sum"] += float(value)
        elif name.endswith("_bucket"):
            le = kv["le"].strip('"')
            d["buckets"][le] = d["buckets"].get(le, 0.0) + float(value)
    return out


def p99_le(o):
    """The smallest bucket bound holding 99 % of the observations (seconds)."""
    edges = sorted((float(le), n) for le, n in o["buckets"].items() if le != "+Inf")
    return next((le for le, n in edges if n >= 0.99 * o["count"]), float("inf"))


def state_report(after, before, pairs):
    """Per Redis op: calls per pair, mean and p99 (bucket bound) in ms; per request path (a
    route, or `job run`): the same for the summed state time of one request; and the state ms
    per pair."""
    hists = {}
    for aft, bef in zip(after, before):
        for key, d in aft.items():
            b = bef.get(key, {"count": 0.0, "sum": 0.0, "buckets": {}})
            o = hists.setdefault(key, {"count": 0.0, "sum": 0.0, "buckets": {}})
            o["count"] += d["count"] - b["count"]
            o["sum"] += d["sum"] - b["sum"]
            for le, n in d["buckets"].items():
                o["buckets"][le] = o["buckets"].get(le, 0.0) + n - b["buckets"].get(le, 0.0)
    if not hists or not pairs:
        return {}
    ops, paths, total, critical = {}, {}, 0.0, 0.0
    for (metric, label), o in sorted(hists.items()):
        if o["count"] <= 0:
            continue
        row = {"per_pair": round(o["count"] / pairs, 2),
               "mean_ms": round(1e3 * o["sum"] / o["count"], 3), "p99_ms_le": p99_le(o) * 1e3}
        if metric == PATH_METRIC:
            paths[label] = row
            continue
        ops[label] = row
        if label != "queue read":  # a blocking wait for work, not a cost
            total += o["sum"]
        if label in CRITICAL:
            critical += o["sum"]
    out = {"state_ops": ops, "state_per_request": paths,
           "state_ms_per_pair": round(1e3 * total / pairs, 2),
           "critical_state_ms_per_pair": round(1e3 * critical / pairs, 2)}
    # One pair's own state calls: the match request's; a job's submission plus its run (the
    # sum of the two p99 bounds bounds the p99 of their sum). Polls are the client's choice.
    if "/v1/match" in paths:
        out["pair_state_p99_ms_le"] = paths["/v1/match"]["p99_ms_le"]
    elif "/v1/jobs" in paths and "job run" in paths:
        out["pair_state_p99_ms_le"] = round(
            paths["/v1/jobs"]["p99_ms_le"] + paths["job run"]["p99_ms_le"], 2)
    return out


# The Redis calls a request waits for (the rest run beside the work or are the client's polls).
CRITICAL = {"queue job", "queue start", "get mesh", "finish job", "queue ack"}


if __name__ == "__main__":
    main()
