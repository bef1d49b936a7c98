"""`moca3d serve` under load: N concurrent clients on loopback against one client sending one request at a time.

The demo's network (recipe `demo`, random weights) and its tiny random DINOv3 (64 wide, 2 blocks), as
benchmarks/predict.py builds them, serve synthetic pictures (`moca3d synth`) with their objects'
2D boxes. A real `moca3d serve` process; each phase sends a bounded number of requests within a
bounded time: first one client, request after request, then `--clients` clients at once, the two
alternating `--rounds` times so that a neighbour's load hits both alike. Printed per phase:
requests/s, p50/p99 latency, errors, the server's CPU seconds per request and its peak RSS (every
worker process summed), the mean images per backbone pass the batcher achieved, and the cores the
server's threads were runnable without getting one (a neighbour's load: then the ratio measures it),
and this process's own CPU per request (the clients share the machine's cores with the server).

The default server is the recipe's (`serve.threads: null`, the free cores; `serve.model_threads: 1`);
`--threads N` and `--model-threads M` set `--threads` and `serve.model_threads`.

`--threads-table` starts one server per setting (the recipe's defaults, then `--threads T
serve.model_threads=M` for each T/M in `--settings`), the settings interleaved round by round, and
prints for each the `--clients` phase's requests/s, p50 latency and images per backbone pass, with the
ratio to the defaults: what docs/serve.md's advice rests on.

    python benchmarks/serve.py [--clients 16] [--requests 200] [--seconds 60] [--rounds 2] [--threads T]
                               [--workers 1] [--model-threads 1] [--images 24]
    python benchmarks/serve.py --threads-table [--settings 1/1,1/2,2/1] [--clients 16] [--requests 120]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from predict import build  # noqa: E402  (benchmarks/predict.py: the same model and pictures)

from moca3d_cli.console import print_table  # noqa: E402
from moca3d_cli.serve.client import Client  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def processes(pid: int) -> list[int]:
    """The server and its worker processes."""
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        children = []
    return [pid] + [q for c in children for q in processes(int(c))]


def proc_status(pid: int, key: str) -> int:
    """A /proc/PID/status field in bytes (VmHWM: peak RSS, VmRSS: now)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0
    for line in text.splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    return 0


def sched_seconds(pids: list[int]) -> tuple[float, float]:
    """(seconds on a CPU, seconds runnable but waiting for one) over every thread of `pids` (/proc schedstat):
    the second is what neighbours' load took from the server."""
    run = wait = 0
    for pid in pids:
        try:
            tasks = list(Path(f"/proc/{pid}/task").iterdir())
        except OSError:         # a helper process that has exited
            continue
        for task in tasks:
            try:
                on_cpu, queued, _ = (int(v) for v in (task / "schedstat").read_text().split())
            except (OSError, ValueError):
                continue
            run, wait = run + on_cpu, wait + queued
    return run / 1e9, wait / 1e9


def workers_loaded(pid: int, workers: int) -> bool:
    """Every worker up, its RSS no longer growing (the first to load answers /healthz before the others)."""
    if workers == 1:
        return True
    before = [proc_status(p, "VmRSS") for p in processes(pid)]
    time.sleep(1.0)
    after = [proc_status(p, "VmRSS") for p in processes(pid)]
    big = [b for b in after if b > 200 * 2**20]     # the workers, not uvicorn's small helper processes
    return len(big) >= workers and len(before) == len(after) and all(
        abs(a - b) < 2**20 for a, b in zip(before, after, strict=True))


def start_server(data: dict, port: int, args, log: Path, threads: int | None = None,
                 model_threads: int | None = None) -> subprocess.Popen:
    """`moca3d serve` with `threads` (None: the recipe's, the free cores) and `model_threads` (None: the recipe's)."""
    cmd = [sys.executable, "-m", "moca3d_cli.cli", "serve", "--checkpoint", str(data["checkpoint"]),
           "--backbone", str(data["backbone"]), "--port", str(port), "--workers", str(args.workers), "--device",
           "cpu", "serve.max_queue=256"]
    cmd += [] if threads is None else ["--threads", str(threads)]
    cmd += [] if model_threads is None else [f"serve.model_threads={model_threads}"]
    proc = subprocess.Popen(cmd, stdout=open(log, "wb"), stderr=subprocess.STDOUT, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {log.read_text()[-2000:]}")
        try:
            if (Client(f"http://127.0.0.1:{port}", timeout_s=2).request("GET", "/healthz")[0] == 200
                    and workers_loaded(proc.pid, args.workers)):
                return proc
        except OSError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("server not up within 180 s")


def requests_of(data: dict) -> list[tuple[bytes, list]]:
    """(picture bytes, its boxes x1,y1,x2,y2) per synthetic image."""
    per_file: dict = {}
    for d in data["dets"]:
        x, y, w, h = d["bbox"]
        per_file.setdefault(d["file_name"], []).append([x, y, x + w, y + h])
    return [((data["images"] / name).read_bytes(), boxes) for name, boxes in sorted(per_file.items())]


def phase(url: str, jobs: list, clients: int, count: int, seconds: float) -> dict:
    """`clients` threads, each with its own connection, sending requests until `count` or `seconds` are spent."""
    latencies: list[float] = []
    errors = [0]
    sent = [0]
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def client():
        c = Client(url, timeout_s=120)
        while True:
            with lock:
                if sent[0] >= count or time.monotonic() > stop_at:
                    return
                k = sent[0]
                sent[0] += 1
            image, boxes = jobs[k % len(jobs)]
            t0 = time.perf_counter()
            try:
                status, _ = c.predict(image, boxes, filename="x.jpg")
            except OSError:
                status = 0
            dt = time.perf_counter() - t0
            with lock:
                latencies.append(dt)
                errors[0] += status != 200

    threads = [threading.Thread(target=client) for _ in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat = np.array(latencies) * 1000
    return {"requests": len(lat), "errors": errors[0], "rps": len(lat) / wall, "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--requests", type=int, default=200, help="per phase, at most")
    ap.add_argument("--seconds", type=float, default=60.0, help="per phase, at most")
    ap.add_argument("--rounds", type=int, default=2, help="one-client and N-client phases, alternating")
    ap.add_argument("--threads", type=int, default=None, help="--threads (default: the recipe's, the free cores)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--model-threads", type=int, default=None, help="serve.model_threads (default: the recipe's)")
    ap.add_argument("--images", type=int, default=24, help="synthetic pictures the clients cycle through")
    ap.add_argument("--threads-table", action="store_true", help="requests/s against --threads and model_threads")
    ap.add_argument("--settings", default="1/1,1/2,2/1", help="with --threads-table: THREADS/MODEL_THREADS, ...")
    args = ap.parse_args()
    if args.threads_table:
        return threads_table(args)
    with tempfile.TemporaryDirectory() as tmp:
        root = build(Path(tmp), args.images)
        data = {"checkpoint": root / "demo_random.safetensors", "backbone": root / "dinov3_tiny.pth",
                "dets": json.loads((root / "dets.json").read_text()), "images": root / "synth"}
        jobs = requests_of(data)
        port = free_port()
        proc = start_server(data, port, args, Path(tmp) / "server.log", args.threads, args.model_threads)
        url = f"http://127.0.0.1:{port}"
        try:
            loaded = [proc_status(p, "VmRSS") for p in processes(proc.pid)]     # models loaded, no request yet
            phase(url, jobs, 1, 5, 30)      # warm-up: first-call allocations out of the figures
            rows = run_rounds(url, jobs, proc, args)
            peak = [proc_status(p, "VmHWM") for p in processes(proc.pid)]
        finally:
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=120)
    report(rows, loaded, peak, args, code)


def one_setting(data: dict, jobs: list, args, log: Path, threads, model_threads) -> dict:
    """A fresh server with these settings: a warm-up, then one `--clients` phase; -> its figures."""
    port = free_port()
    proc = start_server(data, port, args, log, threads, model_threads)
    url = f"http://127.0.0.1:{port}"
    try:
        phase(url, jobs, 1, 5, 30)
        _, before = Client(url).json("GET", "/v1/stats")
        row = phase(url, jobs, args.clients, args.requests, args.seconds)
        _, after = Client(url).json("GET", "/v1/stats")
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    row["images_per_pass"] = (after["images"] - before["images"]) / max(after["batches"] - before["batches"], 1)
    return row


def threads_table(args) -> None:
    settings = [(None, None)] + [tuple(int(v) for v in s.split("/")) for s in args.settings.split(",")]
    rows: dict = {s: [] for s in settings}
    with tempfile.TemporaryDirectory() as tmp:
        root = build(Path(tmp), args.images)
        data = {"checkpoint": root / "demo_random.safetensors", "backbone": root / "dinov3_tiny.pth",
                "dets": json.loads((root / "dets.json").read_text()), "images": root / "synth"}
        jobs = requests_of(data)
        for _ in range(args.rounds):
            for s in settings:
                rows[s].append(one_setting(data, jobs, args, Path(tmp) / "server.log", *s))
    base = np.median([r["rps"] for r in rows[settings[0]]])
    table = Table(title=f"moca3d serve, {args.clients} clients, demo network + tiny DINOv3, cpu, {os.cpu_count()} "
                        f"cores, load {os.getloadavg()[0]:.1f}; median of {args.rounds} interleaved rounds")
    for col in ("setting", "req/s", "p50 ms", "images/pass", "errors", "req/s / defaults"):
        table.add_column(col, justify="right" if col != "setting" else "left")
    for s in settings:
        name = "defaults (threads: free cores, model_threads 1)" if s[0] is None else \
            f"--threads {s[0]} serve.model_threads={s[1]}"
        rps = np.median([r["rps"] for r in rows[s]])
        table.add_row(name, f"{rps:.1f}", f"{np.median([r['p50'] for r in rows[s]]):.0f}",
                      f"{np.median([r['images_per_pass'] for r in rows[s]]):.1f}",
                      str(sum(r["errors"] for r in rows[s])), f"{rps / base:.2f}")
    print_table(table)


def run_rounds(url: str, jobs: list, proc: subprocess.Popen, args) -> list[dict]:
    rows = []
    for r in range(args.rounds):
        for clients in (1, args.clients):
            pids = processes(proc.pid)
            _, before = Client(url).json("GET", "/v1/stats")
            cpu0, wait0 = sched_seconds(pids)
            t0, client0 = time.perf_counter(), time.process_time()
            row = phase(url, jobs, clients, args.requests, args.seconds)
            wall, client_cpu = time.perf_counter() - t0, time.process_time() - client0
            _, after = Client(url).json("GET", "/v1/stats")
            cpu1, wait1 = sched_seconds(pids)
            per_request_ms = 1000 / max(row["requests"], 1)
            row.update(round=r + 1, clients=clients, cpu_per_request_ms=(cpu1 - cpu0) * per_request_ms,
                       cores_busy=(cpu1 - cpu0) / wall, cores_waiting=(wait1 - wait0) / wall,
                       client_cpu_per_request_ms=client_cpu * per_request_ms)
            passes = after["batches"] - before["batches"]
            # /v1/stats answers for the one worker that took the call: a batching figure only with one worker
            row["images_per_pass"] = ((after["images"] - before["images"]) / max(passes, 1)
                                      if args.workers == 1 else None)
            rows.append(row)
    return rows


def report(rows: list[dict], loaded: list[int], peak: list[int], args, exit_code: int) -> None:
    table = Table(title=f"moca3d serve, demo network + tiny DINOv3, {args.workers} worker(s) x "
                        f"{args.model_threads or 'default'} model thread(s) x {args.threads or 'auto'} torch "
                        f"thread(s), {os.cpu_count()} CPUs")
    for col in ("round", "clients", "requests", "errors", "req/s", "p50 ms", "p99 ms", "server CPU ms/req",
                "server cores busy", "cores runnable, no CPU", "client CPU ms/req", "images/pass"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(str(r["round"]), str(r["clients"]), str(r["requests"]), str(r["errors"]), f"{r['rps']:.1f}",
                      f"{r['p50']:.0f}", f"{r['p99']:.0f}", f"{r['cpu_per_request_ms']:.1f}",
                      f"{r['cores_busy']:.2f}", f"{r['cores_waiting']:.2f}", f"{r['client_cpu_per_request_ms']:.1f}",
                      "—" if r["images_per_pass"] is None else f"{r['images_per_pass']:.1f}")
    print_table(table)
    one = np.median([r["rps"] for r in rows if r["clients"] == 1])
    many = np.median([r["rps"] for r in rows if r["clients"] == args.clients])
    errors = sum(r["errors"] for r in rows)
    print(f"throughput ratio, {args.clients} clients / 1 client (medians over {args.rounds} interleaved rounds): "
          f"{many / one:.2f}x with {errors} errors (issue 22's target: >= 2x, no error)")
    def mib(values):
        return ", ".join(f"{b / 2**20:.0f}" for b in values) + f" (total {sum(values) / 2**20:.0f}) MiB"

    print(f"errors: {errors}; server exit status after SIGTERM: {exit_code}")
    print(f"RSS per process (the server, then uvicorn's workers), models loaded: {mib(loaded)}; peak: {mib(peak)}")


if __name__ == "__main__":
    main()
