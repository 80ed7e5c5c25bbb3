"""Endurance: sessions of varied length start and end throughout a long run
against one `recell serve`, while the server's memory is sampled.

The script starts the server itself (pinned with --server-cpus), waits for
/readyz, then keeps --sessions sessions streaming from --workers concurrent
`recell load` processes (pinned with --load-cpus). Each worker runs one load
after another, each with a length drawn from --lengths, so that sessions start
and end at different moments all through the run. Every 10 s it samples the
server's resident memory (VmRSS), its CPU time and its engine counters from
/metrics. At the end it prints, as Markdown:

- RSS after --warmup seconds and at the end, and their ratio;
- per --bucket seconds: the p99 added latency of the loads that ended in it,
  and what the engine did meanwhile (ticks per second, mean batch, mean tick,
  the server's CPU share, the mean wait of a due step for its tick), so that
  a late stretch shows whether the ticks grew dearer or the steps queued;
- frames expected, received, missing, duplicated and out of order, sessions
  refused and failed.

It exits 1 if a frame was lost, duplicated or out of order, if a session
failed or was refused, or if RSS at the end exceeds RSS after the warmup by
more than --rss-tolerance. The hour of benches/BENCHMARKS.md:

    python3 benches/soak.py --seconds 3600 --warmup 300 --sessions 28 --workers 5 \\
        --server-cpus 0 --load-cpus 1 --serve-flags "--max-cpu-load 0" \\
        --json benches/results/soak-3600-28-s16.json

scripts/test runs a 60-second version.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COUNTS = ("frames_expected", "frames_received", "frames_missing", "frames_duplicated", "frames_out_of_order")
# The /metrics series sampled beside RSS: sums and counts, so that any two
# samples give the means between them.
TICK_SECONDS, TICKS = "recell_step_duration_seconds_sum", "recell_step_duration_seconds_count"
BATCHED = "recell_step_batch_size_sum"
WAIT_SECONDS = 'recell_frame_stage_seconds_sum{stage="wait_for_tick"}'
WAITS = 'recell_frame_stage_seconds_count{stage="wait_for_tick"}'
ENGINE_SERIES = (TICK_SECONDS, TICKS, BATCHED, WAIT_SECONDS, WAITS)
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


@dataclass
class Soak:
    started: float
    rss: list[tuple[float, int]] = field(default_factory=list)
    engine: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    loads: list[tuple[float, dict]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add_load(self, report: dict) -> None:
        with self.lock:
            self.loads.append((time.monotonic() - self.started, report))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pinned(cpus: str | None, command: list[str]) -> list[str]:
    return ["taskset", "-c", cpus, *command] if cpus else command


def wait_until_ready(url: str, server: subprocess.Popen, patience: float = 120.0) -> None:
    deadline = time.monotonic() + patience
    while time.monotonic() < deadline:
        if server.poll() is not None:
            sys.exit(f"error: the server exited with {server.returncode} before it was ready")
        try:
            with urllib.request.urlopen(url, timeout=1) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.2)
    sys.exit(f"error: {url} did not answer 200 within {patience:.0f} s")


def resident_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def cpu_seconds(pid: int) -> float:
    """User plus system CPU time of a process (fields 14 and 15 of /proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def engine_sample(metrics_url: str, pid: int) -> dict[str, float]:
    """The ENGINE_SERIES values now, and the server's CPU seconds."""
    with urllib.request.urlopen(metrics_url, timeout=5) as response:
        text = response.read().decode()
    values = {}
    for line in text.splitlines():
        name, _, value = line.rpartition(" ")
        if name in ENGINE_SERIES:
            values[name] = float(value)
    values["cpu_seconds"] = cpu_seconds(pid)
    return values


def engine_row(soak: Soak, low: float, high: float) -> str:
    """Ticks/s, mean batch, mean tick (ms), CPU share and mean wait for a tick (ms) between two samples."""
    inside = [(t, sample) for t, sample in soak.engine if low <= t <= high]
    if len(inside) < 2:
        return "- | - | - | - | -"
    (t0, first), (t1, last) = inside[0], inside[-1]
    delta = {key: last.get(key, 0.0) - first.get(key, 0.0) for key in last}
    ticks, seconds = delta[TICKS], t1 - t0
    if ticks == 0:
        return "0 | - | - | - | -"
    cells = [
        f"{ticks / seconds:.0f}",
        f"{delta[BATCHED] / ticks:.2f}",
        f"{delta[TICK_SECONDS] / ticks * 1e3:.2f}",
        f"{delta['cpu_seconds'] / seconds:.2f}",
        f"{delta[WAIT_SECONDS] / max(delta[WAITS], 1) * 1e3:.2f}",
    ]
    return " | ".join(cells)


def worker(args, url: str, sessions: int, seed: int, deadline: float, soak: Soak, scratch: Path) -> None:
    """Runs loads back to back until the next one would end past `deadline`."""
    lengths = random.Random(seed)
    run = 0
    while True:
        length = lengths.choice(args.lengths)
        if time.monotonic() + length > deadline:
            return
        report_path = scratch / f"worker{seed}-{run}.json"
        command = [str(args.bin), "load", "--url", url, "--sessions", str(sessions), "--duration", str(length)]
        command += ["--wav", str(args.wav), "--json", str(report_path)]
        subprocess.run(pinned(args.load_cpus, command), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if report_path.is_file():
            soak.add_load(json.loads(report_path.read_text()))
        else:
            missing = {"message": f"recell load wrote no report (worker {seed})", "sessions": sessions}
            soak.add_load({"errors": [missing]})
        run += 1


def sample(soak: Soak, pid: int, metrics_url: str) -> None:
    now = time.monotonic() - soak.started
    soak.rss.append((now, resident_bytes(pid)))
    soak.engine.append((now, engine_sample(metrics_url, pid)))


def summary(args, soak: Soak) -> tuple[str, bool]:
    warm = next((rss for t, rss in soak.rss if t >= args.warmup), soak.rss[-1][1])
    end = soak.rss[-1][1]
    growth = end / warm - 1.0
    totals = {key: sum(r.get(key, 0) for _, r in soak.loads) for key in COUNTS}
    refused = sum(r.get("rejected", 0) for _, r in soak.loads)
    failed = sum(group["sessions"] for _, r in soak.loads for group in r.get("errors", [])) - refused
    lines = [
        f"{args.seconds:.0f} s, {args.sessions} sessions from {args.workers} workers, lengths {args.lengths} s",
        "",
        "| RSS after warm-up (MB) | RSS at the end (MB) | growth |",
        "|---:|---:|---:|",
        f"| {warm / 1e6:.1f} | {end / 1e6:.1f} | {growth * 100:+.1f} % |",
        "",
        "| loads ending in | loads | p99 added latency, median / largest of the loads (ms) "
        "| ticks/s | mean batch | mean tick (ms) | server CPU (cores) | wait for tick (ms) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    bucket_count = max(1, int(args.seconds // args.bucket))
    for bucket in range(bucket_count):
        low, high = bucket * args.bucket, (bucket + 1) * args.bucket
        # The last row also takes the loads that ended after the deadline.
        until = float("inf") if bucket == bucket_count - 1 else high
        p99s = sorted(r["p99_ms"] for t, r in soak.loads if low <= t < until and "p99_ms" in r)
        middle = f"{p99s[len(p99s) // 2]:.1f} / {p99s[-1]:.1f}" if p99s else "-"
        lines.append(f"| {low:.0f}-{high:.0f} s | {len(p99s)} | {middle} | {engine_row(soak, low, high)} |")
    lines += ["", " · ".join(f"{key} {value}" for key, value in totals.items()), f"refused {refused}, failed {failed}"]
    intact = totals["frames_received"] == totals["frames_expected"] and not any(
        totals[key] for key in ("frames_missing", "frames_duplicated", "frames_out_of_order")
    )
    healthy = intact and refused == 0 and failed == 0 and growth <= args.rss_tolerance
    return "\n".join(lines), healthy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bin", type=Path, default=ROOT / "target/release/recell")
    parser.add_argument("--seconds", type=float, default=3600)
    parser.add_argument("--warmup", type=float, default=300, help="seconds before the RSS that the end is held to")
    parser.add_argument("--sessions", type=int, default=16, help="sessions streaming at once")
    parser.add_argument("--workers", type=int, default=4, help="concurrent `recell load` processes")
    parser.add_argument("--lengths", type=float, nargs="+", default=[5, 10, 20, 40, 80], help="session lengths, s")
    parser.add_argument("--bucket", type=float, default=300, help="seconds per row of the latency table")
    parser.add_argument("--rss-tolerance", type=float, default=0.05)
    parser.add_argument("--wav", type=Path, default=ROOT / "tests/data/speech/mary.wav")
    parser.add_argument("--server-cpus", help="taskset CPU list for the server")
    parser.add_argument("--load-cpus", help="taskset CPU list for the load generators")
    parser.add_argument("--json", type=Path, help="also write the samples and reports here")
    parser.add_argument("--serve-flags", default="", help="more flags for `recell serve`, e.g. '--max-cpu-load 0'")
    args = parser.parse_args()
    if args.sessions < args.workers:
        sys.exit("error: --sessions must be at least --workers (each worker streams its share)")
    if not args.bin.is_file():
        sys.exit(f"error: {args.bin} not found (cargo build --release)")

    port = free_port()
    server = subprocess.Popen(
        pinned(args.server_cpus, [str(args.bin), "serve", "--addr", f"127.0.0.1:{port}", *args.serve_flags.split()]),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_until_ready(f"http://127.0.0.1:{port}/readyz", server)
        soak = Soak(started=time.monotonic())
        deadline = soak.started + args.seconds
        url = f"ws://127.0.0.1:{port}/v1/stream"
        metrics_url = f"http://127.0.0.1:{port}/metrics"
        shares = [args.sessions // args.workers + (i < args.sessions % args.workers) for i in range(args.workers)]
        with tempfile.TemporaryDirectory() as scratch:
            threads = [
                threading.Thread(target=worker, args=(args, url, share, i, deadline, soak, Path(scratch)))
                for i, share in enumerate(shares)
            ]
            for thread in threads:
                thread.start()
            while any(thread.is_alive() for thread in threads):
                sample(soak, server.pid, metrics_url)
                for thread in threads:
                    thread.join(timeout=10 / len(threads))
            sample(soak, server.pid, metrics_url)
    finally:
        server.terminate()
        server.wait(timeout=60)
    text, healthy = summary(args, soak)
    print(text)
    if args.json:
        args.json.write_text(json.dumps({"rss": soak.rss, "engine": soak.engine, "loads": soak.loads}, indent=1))
    sys.exit(0 if healthy else 1)


if __name__ == "__main__":
    main()
