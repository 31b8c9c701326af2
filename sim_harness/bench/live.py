"""`cuas bench --suite live`: 1, 4, 16 and 64 arrays published concurrently in real time on
loopback.

16 arrays are measured twice: all in one runner process, and with `--workers 2`; 64 with
`--workers auto` (one worker per core here), 60 s, with the runner's RSS over time. 4 arrays
are measured once more with the operator's page running beside the runner (`cuas view
--config` as its own process, subscribed to the site, with one client reading its event
stream as an open page does), against the same 4 arrays without it in the same run: the
view's load on the runner is its zenoh deliveries of tracks and status, nothing else.

For each N, `cuas run` runs as its own process (loopback-only zenoh, classical
localizer, fixed:0.5 policy); this process publishes N arrays at once, a MicNodePublisher
per array, all paced by one thread (`play_all`: one encode per 20 ms tick, one put per
array), for 30 s (64 arrays: 60 s; 10 s each with `quick`). Figures:

- chunks lost: published - arrived at the runner's zenoh callbacks; chunks dropped by the
  runner (DROP_COUNTERS: its bounded per-array queues full); and chunks that arrived but
  were still queued when the runner was stopped 0.5 s after the publishers, after its
  bounded drain (gcs_plugin.app.live.STOP_DRAIN_S: the runner falling behind real time);
- added latency p50 / p99: last needed chunk available -> track published
  (runner counters), against the baseline of the step's compute alone
  (median L_i of the same pipeline fed in-process, measured in the same run);
- CPU per array: the runner process's user+system CPU over the publishing
  interval / wall time / N, in % of one core, against N = 1 (goal <= 2.5 %, met only when
  the runner kept up: a starved runner uses little CPU because it got little);
- RSS of the runner and its workers, sampled every second (64 arrays: flat within 5 %
  over the last 50 s is the goal).

Glossary: M microphones, N arrays.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from adapters.types import ArrayGeometry, AudioChunk
from adapters.wire import WIRE_VERSION, encode_chunk
from adapters.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session
from adapters.zenoh_publisher import DEFAULT_CHUNK_FRAMES, MicNodePublisher, PlayStats
from gcs_plugin.app.config import ModelsConfig
from gcs_plugin.app.live import build_pipeline
from sim_harness.bench.rows import BenchRow

REPO = Path(__file__).resolve().parents[2]
FS = 48000
POS = [[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]]
SITE = "bench"


DROP_COUNTERS = ("queue_dropped", "queue_bytes_dropped", "too_big", "foreign",
                 "hold_bytes_dropped")
"""The runner's counters of chunks that arrived and were dropped before the loop saw them
(adapters.zenoh_source): a runner far behind fills its bounded per-array queues."""


def synthetic_audio(seconds: float, seed: int = 0) -> np.ndarray:
    """(4, N) float32, int16-exact: a noise source with per-mic integer delays + sensor noise."""
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    s = rng.standard_normal(n + 64, dtype=np.float32) * 0.1
    x = np.stack([s[d:d + n] for d in (10, 14, 19, 12)])
    x += 0.005 * rng.standard_normal(x.shape, dtype=np.float32)
    return (np.round(x * 32768) / 32768).astype(np.float32)


def play_all(pubs: list[MicNodePublisher], audio: np.ndarray, stop: threading.Event,
             chunk_frames: int = DEFAULT_CHUNK_FRAMES,
             clock: Callable[[], float] = time.monotonic) -> PlayStats:
    """Play `audio` (M, N) float32 in a loop on every publisher at once, in real time, from
    this one thread, until `stop` is set: every chunk_frames (20 ms) tick, one payload is
    encoded (the arrays share the audio, seq, first_sample and capture time, and the wire
    header names no array) and put on each array's key (MicNodePublisher.publish_raw, with
    that publisher's source info), on the absolute schedule of `MicNodePublisher.play`.

    One thread instead of one per array: 64 pacing threads of their own took about 30 % of
    the machine's samples at 16 arrays (their wake-ups, GIL hand-overs and 64 encodes of
    the same chunk) and still ran 35 s late at 64. Returns the stats of one array (chunks
    per array; max_late_s of the tick that went out latest, all arrays included)."""
    fs = pubs[0].geometry.fs
    n_total = audio.shape[1]
    t_start = clock()
    utc_start_ns = time.time_ns()
    max_late = 0.0
    frames = pos = seq = chunks = 0
    while not stop.is_set():
        if pos >= n_total:
            pos = 0
        block = audio[:, pos:pos + chunk_frames]
        wait = t_start + (frames + block.shape[1]) / fs - clock()
        if wait > 0 and stop.wait(wait):
            break
        payload = encode_chunk(AudioChunk(pubs[0].geometry.array_id, seq, frames,
                                          utc_start_ns + round(frames / fs * 1e9), fs, block),
                               "int16", WIRE_VERSION)
        for p in pubs:
            p.publish_raw(payload)
        # lateness of the tick's last put against the chunk's due time
        max_late = max(max_late, clock() - (t_start + (frames + block.shape[1]) / fs))
        seq = (seq + 1) % (1 << 32)
        chunks += 1
        frames += block.shape[1]
        pos += block.shape[1]
    return PlayStats(chunks=chunks, frames=frames, max_late_s=max_late, wall_s=clock() - t_start)


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _tree_sum(pid: int, value: Callable[[int], float]) -> float:
    """value(p) summed over `pid` and its live children (the worker processes); a child
    that is gone (OSError) counts 0."""
    total = value(pid)
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            kids = [int(c) for c in fh.read().split()]
    except OSError:
        kids = []
    for k in kids:
        try:
            total += value(k)
        except OSError:
            continue
    return total


def _rss_mb(p: int) -> float:
    """Resident memory of process p, MiB."""
    with open(f"/proc/{p}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def _cpu_tree_s(pid: int) -> float:
    """CPU seconds of `pid` and its live children (the worker processes)."""
    return _tree_sum(pid, _cpu_s)


def _rss_tree_mb(pid: int) -> float:
    """Resident memory (MiB) of `pid` and its live children (the worker processes)."""
    return _tree_sum(pid, _rss_mb)


def rss_flatness(samples: list[tuple[float, float]], last_s: float) -> float:
    """(max - min) / min of the RSS samples (t s, MiB) in the last `last_s` seconds (NaN with
    fewer than two): 0.05 = flat within 5 %."""
    if not samples:
        return float("nan")
    t_end = samples[-1][0]
    tail = [m for t, m in samples if t >= t_end - last_s]
    if len(tail) < 2 or min(tail) <= 0:
        return float("nan")
    return (max(tail) - min(tail)) / min(tail)


def _site_toml(path: Path, endpoint: str, n: int) -> Path:
    doc = {"site": {"name": SITE, "lat": 47.0, "lon": 8.0, "alt_amsl": 400.0},
           "zenoh": {"mode": "peer", "listen": [endpoint], "connect": [],
                     "multicast_scouting": False},
           "arrays": [{"id": f"a{i}", "mic_positions": POS, "fs": FS, "full_scale_pa": 20.0}
                      for i in range(n)],
           "models": {"localizer": "classical", "policy": "fixed:0.5"}}
    path.write_text(tomli_w.dumps(doc))
    return path


def compute_baseline_ms(audio: np.ndarray) -> float:
    """Median L_i (ms) of the same pipeline fed in-process (no zenoh, no threads)."""

    g = ArrayGeometry(np.array(POS), FS, "a0")
    p = build_pipeline(g, ModelsConfig(policy="fixed:0.5"), 20.0)
    li = []
    for i in range(audio.shape[1] // 960):
        for s in p.push(AudioChunk("a0", i, i * 960, 0, FS, audio[:, i * 960:(i + 1) * 960])):
            li.append(s.estimate.L_i)
    return float(np.median(li) * 1e3)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _start_view(cfg: Path, ep: str, env: dict[str, str]) -> tuple[subprocess.Popen[str],
                                                                  threading.Event]:
    """`cuas view --config` beside the runner and one client on its /events stream."""
    port = _free_port()
    view = subprocess.Popen([sys.executable, "-m", "cuas.cli", "view", "--config", str(cfg),
                             "--connect", ep, "--listen", f"127.0.0.1:{port}"], cwd=REPO,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            text=True)
    got = threading.Event()

    def client() -> None:
        for _ in range(100):  # wait for the server to listen
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/events", timeout=5) as r:
                    for line in r:
                        if line.startswith(b"data:"):
                            got.set()
            except OSError:
                time.sleep(0.2)
                if view.poll() is not None:
                    return

    threading.Thread(target=client, daemon=True).start()
    return view, got


def measure_live(n_arrays: int, seconds: float, audio: np.ndarray,
                 workers: int | str = 1, with_view: bool = False) -> dict[str, Any]:
    """Publish `n_arrays` arrays for `seconds` against a `cuas run` process (with `workers`
    worker processes, or "auto", and `cuas view` beside it when `with_view`); its figures.
    CPU and RSS (sampled every second while publishing: `rss_mb`, [(t s, MiB)]) count the
    runner and its workers (not the view)."""
    work = Path(tempfile.mkdtemp(prefix="cuas-bench-live-"))
    ep = free_loopback_endpoint()
    cfg = _site_toml(work / "site.toml", ep, n_arrays)
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "cuas.cli", "run", "--config", str(cfg),
                             "--workers", str(workers)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready = threading.Event()

    def drain() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            if "event=ready" in line:
                ready.set()

    threading.Thread(target=drain, daemon=True).start()
    sess = None
    view: subprocess.Popen[str] | None = None
    try:
        if not ready.wait(60):
            raise RuntimeError("cuas run did not come up for the live bench")
        if with_view:
            view, view_got = _start_view(cfg, ep, env)
        sess = open_session(ZenohSettings(connect=(ep,)))
        time.sleep(1.0)  # connected, subscriptions declared
        pubs = [MicNodePublisher(sess, SITE, ArrayGeometry(np.array(POS), FS, f"a{i}"))
                for i in range(n_arrays)]
        time.sleep(0.5)
        stop = threading.Event()
        stats: list[PlayStats] = []  # the one player's, once it returns
        player = threading.Thread(target=lambda: stats.append(play_all(pubs, audio, stop)),
                                  daemon=True)
        cpu0, w0 = _cpu_tree_s(proc.pid), time.monotonic()
        player.start()
        rss: list[tuple[float, float]] = []
        while time.monotonic() - w0 < seconds:
            try:
                rss.append((round(time.monotonic() - w0, 2), round(_rss_tree_mb(proc.pid), 1)))
            except OSError:
                break
            time.sleep(max(0.0, min(1.0, seconds - (time.monotonic() - w0))))
        stop.set()
        player.join(10)
        time.sleep(0.5)
        cpu1, w1 = _cpu_tree_s(proc.pid), time.monotonic()
        for p in pubs:
            p.close()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        if view is not None and not view_got.is_set():
            raise RuntimeError("cuas view sent its page no event during the live bench")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if view is not None:
            view.terminate()
            try:
                view.wait(10)
            except subprocess.TimeoutExpired:
                view.kill()
        if sess is not None:
            sess.close()
    line = [ln for ln in out.splitlines() if ln.startswith("{")][-1]
    tot = json.loads(line)["totals"]
    published = sum(s.chunks for s in stats) * n_arrays  # every array got each chunk
    return {"arrays": n_arrays, "published": published, "received": tot["arrived"],
            "delivered": tot["delivered"], "lost": published - tot["arrived"],
            "dropped": sum(int(tot.get(k, 0)) for k in DROP_COUNTERS),
            "behind": tot["unprocessed_at_stop"], "steps": tot["steps"],
            "latency_p50_ms": tot["latency_ms"]["p50"], "latency_p99_ms": tot["latency_ms"]["p99"],
            "cpu_pct_per_array": 100.0 * (cpu1 - cpu0) / (w1 - w0) / n_arrays,
            "max_late_s": max(s.max_late_s for s in stats),
            "workers": json.loads(line).get("workers", 1), "rss_mb": rss}


def bench_one(n_arrays: int, workers: int | str, seconds: float) -> list[BenchRow]:
    """`cuas bench --suite live --arrays N --workers K --seconds S`: one configuration's rows
    (the goals are those of 64 arrays at 10 Hz: 0 lost, 0 unprocessed at stop, p99 added
    latency <= 50 ms, RSS flat within 5 % over the last 50 s, or the last 5/6 of a shorter
    run). Prints the RSS samples to stderr."""
    audio = synthetic_audio(10.0)
    base_ms = compute_baseline_ms(audio)
    la = os.getloadavg()[0]
    r = measure_live(n_arrays, seconds, audio, workers=workers)
    last = min(50.0, seconds * 5 / 6)
    flat = rss_flatness(r["rss_mb"], last)
    print(f"[bench live] RSS (t s, MiB): {r['rss_mb']}", file=sys.stderr, flush=True)
    label = f"{n_arrays} arrays, {r['workers']} worker(s), {seconds:g} s (load {la:.1f})"
    rss = [m for _, m in r["rss_mb"]]
    return [
        BenchRow("live", f"{label}: chunks lost", float(r["lost"]), "chunks",
                 "chunks published", float(r["published"]), "0", r["lost"] == 0),
        BenchRow("live", f"{label}: chunks dropped by the runner (full queues)",
                 float(r["dropped"]), "chunks", "chunks received", float(r["received"]), "0",
                 r["dropped"] == 0),
        BenchRow("live", f"{label}: chunks the loops processed", float(r["delivered"]),
                 "chunks", "chunks real time asks for", n_arrays * seconds * FS / 960.0),
        BenchRow("live", f"{label}: chunks not yet processed at stop", float(r["behind"]),
                 "chunks", "chunks received", float(r["received"]), "0", r["behind"] == 0),
        BenchRow("live", f"{label}: added latency p50", float(r["latency_p50_ms"]), "ms",
                 "step compute L_i median, in-process", base_ms),
        BenchRow("live", f"{label}: added latency p99", float(r["latency_p99_ms"]), "ms",
                 "step compute L_i median, in-process", base_ms, "<= 50 ms",
                 r["latency_p99_ms"] <= 50.0),
        BenchRow("live", f"{label}: runner CPU per array", r["cpu_pct_per_array"],
                 "% of a core", goal="<= 2.5 % of a core, keeping up",
                 met=r["cpu_pct_per_array"] <= 2.5 and r["behind"] == 0),
        BenchRow("live", f"{label}: RSS at the end (runner + workers)",
                 rss[-1] if rss else float("nan"), "MiB", "RSS at the start",
                 rss[0] if rss else float("nan")),
        BenchRow("live", f"{label}: RSS (max - min) / min over the last {last:.0f} s",
                 100.0 * flat, "%", goal="<= 5 %", met=bool(flat <= 0.05)),
        BenchRow("live", f"{label}: publisher max lateness", r["max_late_s"] * 1e3, "ms"),
    ]


def bench(quick: bool) -> list[BenchRow]:
    """BenchRows for 1, 4, 16 arrays (one process), 16 with 2 workers (30 s each) and 64 with
    --workers auto (60 s: its goals, `bench_one`); 10 s each when quick."""
    seconds = 10.0 if quick else 30.0
    audio = synthetic_audio(10.0)
    base_ms = compute_baseline_ms(audio)
    rows: list[BenchRow] = []
    cpu1 = float("nan")
    cpu4 = p99_4 = float("nan")
    for n, w in ((1, 1), (4, 1), (16, 1), (16, 2)):
        print(f"[bench live] {n} array(s), {w} process(es), {seconds:g} s ...", file=sys.stderr,
              flush=True)
        r = measure_live(n, seconds, audio, workers=w)
        if n == 1:
            cpu1 = r["cpu_pct_per_array"]
        if (n, w) == (4, 1):
            cpu4, p99_4 = r["cpu_pct_per_array"], r["latency_p99_ms"]
        label = f"{n}" if w == 1 else f"{n} ({w} workers)"
        rows += [
            BenchRow("live", f"{label} arrays: chunks lost", float(r["lost"]), "chunks",
                     "chunks published", float(r["published"]), "0", r["lost"] == 0),
            BenchRow("live", f"{label} arrays: chunks not yet processed at stop",
                     float(r["behind"]), "chunks", "chunks received", float(r["received"]), "0",
                     r["behind"] == 0),
            BenchRow("live", f"{label} arrays: added latency p50", float(r["latency_p50_ms"]), "ms",
                     "step compute L_i median, in-process", base_ms),
            BenchRow("live", f"{label} arrays: added latency p99", float(r["latency_p99_ms"]), "ms",
                     "step compute L_i median, in-process", base_ms, "< 20 ms",
                     r["latency_p99_ms"] < 20.0),
            BenchRow("live", f"{label} arrays: runner CPU per array", r["cpu_pct_per_array"],
                     "% of a core", "1 array", cpu1, "<= 2.5 % of a core, keeping up",
                     r["cpu_pct_per_array"] <= 2.5 and r["behind"] == 0),
            BenchRow("live", f"{label} arrays: publisher max lateness", r["max_late_s"] * 1e3,
                     "ms"),
        ]
    print(f"[bench live] 64 arrays, --workers auto, {10.0 if quick else 60.0:g} s ...",
          file=sys.stderr, flush=True)
    rows += bench_one(64, "auto", 10.0 if quick else 60.0)
    print(f"[bench live] 4 array(s) with cuas view beside the runner, {seconds:g} s ...",
          file=sys.stderr, flush=True)
    v = measure_live(4, seconds, audio, with_view=True)
    rows += [
        BenchRow("live", "4 arrays + cuas view: chunks lost", float(v["lost"]), "chunks",
                 "chunks published", float(v["published"]), "0", v["lost"] == 0),
        BenchRow("live", "4 arrays + cuas view: added latency p99", float(v["latency_p99_ms"]),
                 "ms", "4 arrays without the view, same run", p99_4, "< 20 ms",
                 v["latency_p99_ms"] < 20.0),
        BenchRow("live", "4 arrays + cuas view: runner CPU per array", v["cpu_pct_per_array"],
                 "% of a core", "4 arrays without the view, same run", cpu4),
    ]
    return rows


def view_load(repeats: int = 3, seconds: float = 15.0, n_arrays: int = 4) -> dict[str, Any]:
    """The runner with and without `cuas view` beside it, alternating, `repeats` times each:
    medians of p99 added latency and runner CPU per array, and the chunks lost / unprocessed
    (`python -m sim_harness.bench.live view [REPEATS] [SECONDS]`; docs/view.md)."""
    audio = synthetic_audio(10.0)
    runs: dict[str, list[dict[str, Any]]] = {"without": [], "with": []}
    for rep in range(repeats):
        for mode in ("without", "with"):
            r = measure_live(n_arrays, seconds, audio, with_view=mode == "with")
            runs[mode].append(r)
            print(f"[view load] {rep + 1}/{repeats} {mode} view: p99 {r['latency_p99_ms']:.1f} ms, "
                  f"CPU {r['cpu_pct_per_array']:.2f} % per array", file=sys.stderr, flush=True)
    return {mode: {"p99_ms_median": float(np.median([x["latency_p99_ms"] for x in rs])),
                   "cpu_pct_per_array_median": float(np.median([x["cpu_pct_per_array"]
                                                                for x in rs])),
                   "cpu_pct_per_array_range": [float(min(x["cpu_pct_per_array"] for x in rs)),
                                               float(max(x["cpu_pct_per_array"] for x in rs))],
                   "lost": int(sum(x["lost"] for x in rs)),
                   "unprocessed": int(sum(x["behind"] for x in rs))}
            for mode, rs in runs.items()}


def _drain_pipeline(p: Any, q: Any, steps: list[int], k: int) -> None:
    """thread_cost's thread of one array: push every queued chunk until None."""
    while (c := q.get()) is not None:
        steps[k] += len(p.push(c))


def thread_cost(n_arrays: int = 32, seconds: float = 4.0) -> dict[str, float]:
    """Process CPU per fixed:0.5 step (ms) of `n_arrays` in-process pipelines fed the same
    chunks, run on one thread in turn ("one thread", what ZenohSource's handler thread
    does) and each on its own thread fed by a queue ("thread per array", the loop before)
    (`python -m sim_harness.bench.live threads [N] [SECONDS]`)."""
    audio = synthetic_audio(seconds)
    g = ArrayGeometry(np.array(POS), FS, "a0")
    chunks = [AudioChunk("a0", i, i * 960, 0, FS, audio[:, i * 960:(i + 1) * 960].copy())
              for i in range(audio.shape[1] // 960)]
    out: dict[str, float] = {}
    for mode in ("one thread", "thread per array"):
        pipes = [build_pipeline(g, ModelsConfig(policy="fixed:0.5"), 20.0)
                 for _ in range(n_arrays)]
        steps = [0] * n_arrays
        c0 = time.process_time()
        if mode == "one thread":
            for c in chunks:
                for k, p in enumerate(pipes):
                    steps[k] += len(p.push(c))
        else:
            qs: list[queue.SimpleQueue[AudioChunk | None]] = [queue.SimpleQueue()
                                                              for _ in pipes]

            threads = [threading.Thread(target=_drain_pipeline, args=(pipes[k], qs[k], steps, k))
                       for k in range(n_arrays)]
            for th in threads:
                th.start()
            for c in chunks:
                for q in qs:
                    q.put(c)
            for q in qs:
                q.put(None)
            for th in threads:
                th.join()
        out[mode] = (time.process_time() - c0) / sum(steps) * 1e3
    return out


if __name__ == "__main__":
    if sys.argv[1:2] == ["threads"]:
        print(json.dumps(thread_cost(int(sys.argv[2]) if len(sys.argv) > 2 else 32,
                                     float(sys.argv[3]) if len(sys.argv) > 3 else 4.0)))
        sys.exit(0)
    if sys.argv[1:2] == ["view"]:
        print(json.dumps(view_load(int(sys.argv[2]) if len(sys.argv) > 2 else 3,
                                   float(sys.argv[3]) if len(sys.argv) > 3 else 15.0), indent=1))
        sys.exit(0)
    secs = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 1
    wk: int | str = sys.argv[3] if len(sys.argv) > 3 else 1
    wk = wk if wk == "auto" else int(wk)
    print(json.dumps(measure_live(n, secs, synthetic_audio(10.0), workers=wk)))
