"""Where a frame's added latency goes under load: for each session count, runs
`recell load` against a running server and reads the server's per-stage
histograms (`recell_frame_stage_seconds{stage}`, PROTOCOL.md "Timing and
latency") before and after, and prints the p50 and p99 of every stage over
that run beside the load generator's own added latency.

Start the server first, pinned as the measurement needs (benches/BENCHMARKS.md):

    taskset -c 0 target/release/recell serve --addr 127.0.0.1:8080 &
    python3 benches/stages.py --sessions 16 48 --pin 1

The quantiles come from the histogram buckets (doubling bounds from 20 us),
interpolated within a bucket as Prometheus' histogram_quantile does, so they
are good to about a factor of 1.4.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = [
    "input_queue",
    "audio_hold",
    "wait_for_tick",
    "wait_after_end",
    "tick",
    "delivery",
    "pacing_hold",
    "encode",
    "write",
]
BUCKET = re.compile(r'^recell_frame_stage_seconds_bucket\{le="([^"]+)",stage="(\w+)"\} (\S+)$')


def buckets(metrics_url: str) -> dict[str, list[tuple[float, float]]]:
    """Per stage, the cumulative (upper bound, count) pairs of its histogram."""
    with urllib.request.urlopen(metrics_url, timeout=10) as response:
        text = response.read().decode()
    found: dict[str, list[tuple[float, float]]] = {stage: [] for stage in STAGES}
    for line in text.splitlines():
        match = BUCKET.match(line)
        if match and match[2] in found:
            found[match[2]].append((float(match[1]), float(match[3])))
    return found


def quantile(q: float, cumulative: list[tuple[float, float]]) -> float | None:
    """histogram_quantile over cumulative (bound, count) pairs; None without observations."""
    total = cumulative[-1][1] if cumulative else 0.0
    if total == 0:
        return None
    rank = q * total
    lower_bound, lower_count = 0.0, 0.0
    for bound, count in cumulative:
        if count >= rank:
            if bound == float("inf"):
                return lower_bound
            inside = count - lower_count
            return lower_bound + (bound - lower_bound) * ((rank - lower_count) / inside if inside else 1.0)
        lower_bound, lower_count = bound, count
    return lower_bound


def difference(after: list[tuple[float, float]], before: list[tuple[float, float]]) -> list[tuple[float, float]]:
    earlier = dict(before)
    return [(bound, count - earlier.get(bound, 0.0)) for bound, count in after]


def run_load(args: argparse.Namespace, sessions: int) -> dict:
    with tempfile.TemporaryDirectory() as scratch:
        report = Path(scratch) / "load.json"
        command = [str(args.recell), "load", "--url", args.url.replace("http", "ws", 1) + "/v1/stream"]
        command += ["--sessions", str(sessions), "--duration", str(args.duration), "--json", str(report)]
        if args.wav:
            command += ["--wav", str(args.wav)]
        if args.pin is not None:
            command = ["taskset", "-c", str(args.pin), *command]
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return json.loads(report.read_text())


def milliseconds(value: float | None) -> str:
    return "-" if value is None else f"{value * 1000:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--url", default="http://127.0.0.1:8080", help="the running server")
    parser.add_argument("--sessions", type=int, nargs="+", default=[16, 48])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of each load run")
    parser.add_argument("--wav", type=Path, help="recording each session streams (recell load's default if not given)")
    parser.add_argument("--pin", type=int, help="CPU core for the load generator (taskset)")
    parser.add_argument("--recell", type=Path, default=ROOT / "target" / "release" / "recell")
    args = parser.parse_args()
    if not args.recell.is_file():
        sys.exit(f"error: no recell binary at {args.recell} (cargo build --release, or give --recell)")

    print("| sessions | load p50 / p99 (ms) | " + " | ".join(f"{s} p50 / p99" for s in STAGES) + " |")
    print("|---:|---:|" + "---:|" * len(STAGES))
    for sessions in args.sessions:
        before = buckets(args.url + "/metrics")
        load = run_load(args, sessions)
        after = buckets(args.url + "/metrics")
        cells = []
        for stage in STAGES:
            delta = difference(after[stage], before[stage])
            cells.append(f"{milliseconds(quantile(0.5, delta))} / {milliseconds(quantile(0.99, delta))}")
        lost = load["frames_missing"] + load["frames_duplicated"] + load["frames_out_of_order"]
        note = f" ({lost} frames missing, duplicated or out of order)" if lost else ""
        print(f"| {sessions} | {load['p50_ms']:.1f} / {load['p99_ms']:.1f}{note} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
