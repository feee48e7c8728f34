#!/usr/bin/env python3
"""Runs every seqrun benchmark and writes BENCHMARKS.md.

    python3 benches/report.py            # cargo benches, the simulator studies, shared memory
    python3 benches/report.py --no-shm   # without the zenoh build with shared memory
    python3 benches/report.py --only detector   # the completion detector's section alone

The figures come from `cargo bench` (target/seqrun-bench.jsonl, written by benches/common),
from `seqrun bench stop|accuracy --json` and from `examples/detector_cost --json`; each target is checked against them here, so
the verdicts in BENCHMARKS.md are those of this run. The paragraphs that explain a miss are
the findings of profiling it (BENCHMARKS.md says how); they are printed only for a target
this run missed.
"""

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIGURES = os.path.join(ROOT, "target", "seqrun-bench.jsonl")


def run(cmd, **kw):
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    return subprocess.run(cmd, cwd=ROOT, check=True, **kw)


def machine():
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    rustc = subprocess.run(["rustc", "--version"], capture_output=True, text=True).stdout.strip()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "kernel": platform.release(),
        "rustc": rustc,
        "date": datetime.date.today().isoformat(),
    }


def load_figures():
    out = {}
    with open(FIGURES) as f:
        for line in f:
            r = json.loads(line)
            out[(r["group"], r["name"])] = r
    return out


def ms(ns):
    return ns / 1e6


def fmt_time(ns):
    if ns < 1e3:
        return f"{ns:.0f} ns"
    if ns < 1e6:
        return f"{ns / 1e3:.2f} µs"
    return f"{ns / 1e6:.3f} ms"


def verdict(ok):
    return "met" if ok else "**missed**"


MISSES = {
    "zenoh_vs_raw": """What the step adds to the raw query/reply, measured apart (2026-12-14): the row
`engine step, zenoh, server not reading it` is the same step against a server that answers
without decoding, so it is the engine's side alone — the executor's own step (about 2 µs), the
observation's headers (its camera images are appended to the zenoh payload as their own
buffers, without a copy, since 2026-12-14) and decoding the reply. That side was 1.08× to 1.11×
the floor in three runs. The rest is the server's decoding: seqrun's decoder, like a model,
needs each image in one piece, and zenoh delivers a large payload as 64 KB fragments, so the
server gathers them into one buffer — one copy of the observation, about 40 µs for 452 KB
here (a buffer kept from step to step instead of a fresh allocation changed nothing measurable,
A/B on 2026-12-14). Decoding from zenoh's slices would not remove it: a 150 KB image spans three fragments,
so it is copied to be whole whichever way it is read (only shared memory, below, delivers it in
one piece). The floor shares one buffer from query to query; until 2026-12-14 it cloned the
bytes for each query, a copy the engine does not make any more, and against that floor the same
runs gave 1.03× and 1.04×. The ratio against the floor as it is now moved between 1.13× and
1.24× across runs with the machine's load.""",
    "zenoh_vs_websocket": """On TCP loopback, zenoh is slower than a plain websocket for messages
of several hundred KB on this 2-core machine. A profile of the transport benchmark (`perf record
-g -- target/release/deps/transport-* --bench`, which follows the server processes too) puts
about 40 % of all samples in zenoh's own transport threads (`tx-0` about 20 %, `rx-0` and
`rx-1` about 20 %), mostly socket copies and wake-ups (`_copy_from_iter`, `_copy_to_iter`,
`_raw_spin_unlock_irqrestore`, `finish_task_switch`), and about 16 % in user-space `memmove`.
zenoh copies a payload into 64 KB batches on the way out, hands each batch from the session to
its TX thread, and on the way in from its RX thread back, reassembling the fragments: several
copies and thread hand-offs per message, where a websocket writes its frame from the calling
task. zenoh's `lowlatency` transport skips that pipeline but cannot fragment, so it cannot carry
an observation over 64 KB. What zenoh brings instead is routing, discovery, access control, TLS
and shared memory on one host (below).""",
    "episodes": """A candy episode is about 63 inferences and 1,500 simulated control steps, so
10,000 episodes/s needs about 1.6 µs per inference, simulator included; this run needed more (its
figure divided by 63). The profile (`cargo build --release --example episodes` then `perf record
-g target/release/examples/episodes 20000`) spreads that time: the safety rules on each executed
chunk (about 16 %), the simulated VLA's reply — a fresh 50×14 chunk, its `p` and the `sim`
ground-truth fields (about 14 %), the executor's own loop (about 14 %), the allocator (about
13 %: each reply, observation and event allocates), checking the reply (about 4 %). No single
part would get the figure to the target; it would take fewer allocations per inference
throughout. The simulator alone is
below the target too: `target/release/examples/episodes 20000 synchronous floor` makes the
executor's calls (observe, infer, execute the chunk's first rows) in a bare loop, with no
executor, gate, safety rules or events, and ran 9,172 and 9,307 episodes/s (1.72 µs per
inference) on 2026-12-14, against 5,523 and 5,635 for the whole engine in the same minutes. So
10,000/s needs a cheaper simulator as well as a cheaper engine (whose share is about 1.1 µs per
inference); two attempts at the safety rules' loop (runs of neighbouring dimensions without
index checks, min/max instead of clamp) gave the same rows and no measurable gain, and were not
kept; nor did the same treatment of the simulated reply's chunk loop (its hottest loop by the
profile). The profile's per-instruction attribution does not point at a loop whose rewrite
pays; what the figures suggest is the number of allocations and the data touched per
inference. With mimalloc as the global allocator (tried in the example only, not kept), the
simulator alone went to 10,471 and 10,576 episodes/s and the whole engine to 6,174 and 6,069:
allocation is about a tenth of the time, not the half that would be needed. The example counts
allocations too (2026-12-14): 31.9 per inference for the whole engine, 26.8 of them the
simulator's (its observation's image names, shapes and state, its reply's chunk and `sim`
JSON object, the images redrawn as the work progresses); the engine's own share is about 5.
Where the allocations are is therefore mostly the simulator's, and what they cost together is
what mimalloc's faster allocator saved: about 0.3 µs of the 2.8 µs per inference.""",
    "stop_latency": """With one inference in flight at a time, a pipelined stop needs, after the
stage is truly done, the next observation (on average half an inference period later), one
inference (86 ms) and the end of the action under way (up to 20 ms): at best a median of about
86 + 43 = 129 ms, so against synchronous 25-of-50 chunking (median about 250 + 86 = 336 ms) the
best possible ratio is about 2.6×. A 3× lower median needs a second inference in flight, which
only a VLA server that computes two at once (two GPUs, or batching) could answer without
queueing; seqrun keeps one in flight.""",
    "accuracy": """With one inference in flight a reply comes every 86 ms, so a gate that
needs k done-looking replies stops on average about 43 + 86 k ms after done. A gate that treats
replies as independent evidence of their phase (the CUSUM rows) needs about four at 0.1 % early,
since a spurious dip (5 % of replies) looks like done: about 390 ms. The onset model, fitted from
the calibration runs, also weighs when the work usually gets done and how `p` falls before it,
and needs two to three; on 2026-12-16 it gave 0.08 % early and 276 ms at early 0.003, 0.03 % and
309 ms at early 0.001. Five early transitions in 6,000 attempts is a small count: a run of other
seeds can fall either side of 0.1 %.""",
    "shm": """This is zenoh's implicit shared-memory transport (`transport_optimization`, on
by default in a build with `shared-memory`): zenoh copies large queries and replies into a
shared-memory pool and hands them over without the socket. That removes the socket copies, not
the others: zenoh copies the payload into shared memory (the engine's camera images go into it
as their own buffers, since 2026-12-14, so the engine makes no copy of its own first), and the
server copies the received payload out to decode it, with zenoh's thread hand-offs on both
sides. Reaching 0.5 ms would need the engine to encode
straight into a buffer allocated from zenoh's `ShmProvider` and the server to decode in place;
seqrun does not do that. The `shm` feature stays available since it lowers the large step.""",
}


def flow_section(flow, seeds):
    """The control-flow study (`seqrun bench flow --json`) as Markdown lines."""
    out = ["## Control flow on the simulator\n",
           "Command: `seqrun bench flow` (seeds 0..%d, the same seeds for every row of a table). "
           "Completed: runs that ended in success. Truly done: every item done, by ground truth. "
           "Makespan: virtual time per run. Wrong decisions: `next` rules and any-order choices "
           "that ground truth would have taken otherwise.\n" % seeds]
    for study in flow:
        c = study["sim"]
        if c.get("fail_rate", 0) > 0:
            out.append(f"**{study['what']}** (each attempt at a right-arm item slips with "
                       f"probability {c['fail_rate']})\n")
        else:
            out.append(f"**{study['what']}** (each sweet blocked with probability "
                       f"{c['block_rate']}, for up to {c.get('block_s', 20.0):g} s from the start)\n")
        out.append("| task | completed | truly done | sequence errors | makespan median | "
                   "completed: median | mean | timeouts | slipped / recovered | "
                   "prompted while blocked | decisions (wrong) |")
        out.append("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in study["rows"]:
            n = r["episodes"]
            out.append(f"| {r['name']} | {r['completed']}/{n} | {r['truly_done']}/{n} | "
                       f"{r['sequence_errors']} | {r['makespan_median_s']:.1f} s | "
                       f"{r['completed_makespan_median_s']:.1f} s | "
                       f"{r['completed_makespan_mean_s']:.1f} s | {r['timeouts']} | "
                       f"{r['slipped']} / {r['recovered']} | {r['prompted_blocked']} | "
                       f"{r['decisions']} ({r['wrong_decisions']}) |")
        out.append("")
    return out


def accuracy_section(accuracy):
    """The transition-accuracy study (`seqrun bench accuracy --json`) as Markdown lines."""
    out = ["## Transition accuracy on the simulator\n",
           "Same seeds for every strategy; command: `seqrun bench accuracy tasks/candy.yaml`. "
           "Early: stages left before their work was done (sequence errors), of all stage attempts. "
           "Late: from done to the robot's stop. Stalls: stages that ran into their timeout. A fixed "
           "budget ends every stage by its timeout, so its stalls are not counted. Episodes ok: runs "
           "that ended in success; truly done: runs whose every item was done, in order, by ground "
           "truth (the paper's measure). The evidence gate's model is fitted for each noise level "
           "and inference mode from 500 runs on other seeds (1000000 onwards) with every stage on "
           "a budget 25 % longer than the longest stage, so that each runs on past done; "
           "`evidence+onset` rows add its onset model (when the work gets done, and `p` along "
           "the work).\n"]
    out.extend(accuracy_target(accuracy))
    for col in accuracy:
        c = col["sim"]
        preset = f", `p` as the `{c['preset']}` preset models it" if c.get("preset") else ""
        out.append(f"**{col['noise']} noise** (σ = {c['noise']}, spurious dips "
                   f"{c['dip_rate'] * 100:.0f}% of inferences{preset}), 1,000 seeds\n")
        out.append("| strategy | early | late mean | late p95 | stalls | episodes ok | truly done |")
        out.append("|---|---|---|---|---|---|---|")
        for r in col["strategies"]:
            fixed = r["strategy"]["kind"] == "fixed_budget"
            early = f"{r['early']} ({100 * r['early'] / max(r['stages'], 1):.2f}%)"
            stalls = "—" if fixed else str(r["stalls"])
            out.append(f"| {r['name']} | {early} | {r['late_mean_ms']:.0f} ms | "
                       f"{r['late_p95_ms']:.0f} ms | {stalls} | {r['succeeded']}/{r['episodes']} | "
                       f"{r['truly_done']}/{r['episodes']} |")
        out.append("")
    return out


def accuracy_met(accuracy):
    """The evidence gate's target at high noise: the pipelined evidence rows with at most 0.1 %
    early transitions and a mean lateness of at most 300 ms that are also better than debounce 2
    synchronous on both counts; and that debounce 2 row."""
    high = next(c for c in accuracy if c["noise"] == "high")
    rows = {r["name"]: r for r in high["strategies"]}
    d2 = next(r for n, r in rows.items() if n.endswith("debounce 2"))
    met = [r for n, r in rows.items()
           if n.startswith("evidence") and n.endswith(", pipelined")
           and early_rate(r) <= 0.001 and r["late_mean_ms"] <= 300
           and early_rate(r) < early_rate(d2) and r["late_mean_ms"] < d2["late_mean_ms"]]
    return met, d2


def early_rate(r):
    return r["early"] / max(r["stages"], 1)


def accuracy_target(accuracy):
    """The target's line for the accuracy section."""
    met, d2 = accuracy_met(accuracy)
    head = ("**Target** (σ = 0.15 with 5 % dips, 1,000 seeds: an evidence gate with at most 0.1 % "
            "early transitions and a mean lateness of at most 300 ms pipelined, better than "
            f"debounce 2 synchronous on both counts, {100 * early_rate(d2):.2f}% and "
            f"{d2['late_mean_ms']:.0f} ms): ")
    if not met:
        return [head + "**missed** by every row.\n"]
    names = "; ".join(f"`{r['name']}`: {100 * early_rate(r):.2f}%, {r['late_mean_ms']:.0f} ms"
                      for r in met)
    return [head + f"met by {names}.\n"]


def parallel_zenoh(seqrun):
    """One candy-dual run over zenoh: the Python reference VLA server (answering requests at
    the same time, 86 ms each) and `seqrun sim serve --only robot`, at real time. The trace
    says how often the two branches' requests were in flight together."""
    import socket
    import tempfile
    import time

    def port():
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    vla_port, robot_port = port(), port()
    procs = []
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "examples/vla_server.py", "--listen", f"tcp/127.0.0.1:{vla_port}",
             "--schedule", "0.95*12,0.05", "--concurrent", "--delay", "0.086"],
            cwd=ROOT, stdout=subprocess.PIPE, text=True))
        procs.append(subprocess.Popen(
            [seqrun, "sim", "serve", "tasks/candy-dual.yaml", "--only", "robot",
             "--listen", f"tcp/127.0.0.1:{robot_port}", "--sim-image", "224x224"],
            cwd=ROOT, stdout=subprocess.PIPE, text=True))
        for p in procs:
            p.stdout.readline()  # its ready line
        with tempfile.TemporaryDirectory() as d:
            trace = os.path.join(d, "t.jsonl")
            t0 = time.monotonic()
            run([seqrun, "run", "tasks/candy-dual.yaml", "--vla", "zenoh", "--robot", "zenoh",
                 "--connect", f"tcp/127.0.0.1:{vla_port}", "--connect", f"tcp/127.0.0.1:{robot_port}",
                 "-q", "--trace", trace], stdout=subprocess.DEVNULL)
            wall = time.monotonic() - t0
            with open(trace) as f:
                ev = [json.loads(line) for line in f]
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=10)
    spans = {b: [(e["t_ms"] - e["latency_ms"], e["t_ms"]) for e in ev
                 if e["event"] == "inference" and e.get("branch") == b] for b in ("left", "right")}
    overlapping = sum(1 for a in spans["left"]
                      if any(a[0] < b[1] and b[0] < a[1] for b in spans["right"]))
    server = sum(1 for e in ev if e["event"] == "inference"
                 and e.get("reply", {}).get("server", {}).get("in_flight", 0) >= 2)
    finished = [e for e in ev if e["event"] == "run_finished"][0]
    return {"left": len(spans["left"]), "right": len(spans["right"]), "overlapping": overlapping,
            "server_saw_two": server, "outcome": finished["outcome"],
            "makespan_s": finished["t_ms"] / 1000.0, "wall_s": wall}


def parallel_section(rows, z):
    """The parallel-arms study (`seqrun bench parallel --json`) and the zenoh run."""
    out = ["## Parallel arms on the simulator\n",
           "Command: `seqrun bench parallel tasks/candy-dual.yaml --against tasks/candy.yaml` "
           "(seeds 0..%d, default simulator settings, every stage synchronous or every stage "
           "pipelined). Order errors: runs whose work was truly done out of the task's order "
           "(each branch's own order in candy-dual). Unowned moves: control steps that moved an "
           "arm no stage being worked on owned. × sequential: median makespan against candy's "
           "in the same mode; the target is at most 0.6.\n" % rows[0]["episodes"]]
    out.append("| task | inference | completed | truly done | sequence errors | order errors | "
               "unowned moves | makespan median | p95 | × sequential |")
    out.append("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        n = r["episodes"]
        out.append(f"| {r['task']} | {r['inference']} | {r['completed']}/{n} | {r['truly_done']}/{n} | "
                   f"{r['sequence_errors']} | {r['order_errors']} | {r['unowned_moves']} | "
                   f"{r['makespan_median_s']:.1f} s | {r['makespan_p95_s']:.1f} s | "
                   f"{r['makespan_ratio']:.2f} |")
    out.append("")
    out.append("**Over zenoh**, one run of candy-dual against `examples/vla_server.py --concurrent "
               "--delay 0.086` and `seqrun sim serve --only robot` at real time, on loopback: "
               f"outcome {z['outcome']}, {z['makespan_s']:.1f} s. Of the left arm's {z['left']} "
               f"requests, {z['overlapping']} were in flight while one of the right arm's "
               f"({z['right']}) was; the server answered {z['server_saw_two']} requests while "
               "another was being answered.\n")
    return out


DETECTOR_TITLE = "Completion detector, cost per observation"
DETECTOR_TARGET_MS = 2.0


def detector_rows():
    """`examples/detector_cost --json` on one thread: one row per detector and camera size."""
    run(["cargo", "build", "--release", "--locked", "--example", "detector_cost"])
    exe = os.path.join(ROOT, "target", "release", "examples", "detector_cost")
    out = run([exe, "--json"], capture_output=True, text=True,
              env={**os.environ, "RAYON_NUM_THREADS": "1"}).stdout
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def detector_target(rows):
    """The small network's median at the MuJoCo driver's camera size (the target's shape)."""
    return next((r for r in rows if r["detector"] == "small network" and r["cameras"] == "96×128 CHW"), None)


def detector_targets(rows):
    """The Targets table's row of the detector, (name, this run, met), if its shape was timed."""
    t = detector_target(rows)
    if not t:
        return []
    return [(f"completion detector ≤ {DETECTOR_TARGET_MS:g} ms per observation (small network, "
             "three 96×128 cameras, one core)",
             f"{t['median_ms']:.2f} ms (p99 {t['p99_ms']:.2f} ms)", t["median_ms"] <= DETECTOR_TARGET_MS)]


def detector_section(rows, date):
    t = detector_target(rows)
    out = [f"## {DETECTOR_TITLE}\n"]
    out.append(f"`RAYON_NUM_THREADS=1 cargo run --release --example detector_cost` on {date}: "
               "`Detector::score` on one thread, three cameras downscaled inside the detector, "
               "then its network, 14 state values; random weights (the cost does not depend on "
               "them), the SigLIP towers written in Hugging Face's layout and loaded as a "
               "downloaded checkpoint is. Target: at most "
               f"{DETECTOR_TARGET_MS:g} ms median for the small network at the MuJoCo driver's "
               "three 96×128 cameras"
               + (f": {t['median_ms']:.2f} ms, {verdict(t['median_ms'] <= DETECTOR_TARGET_MS)}." if t else ".")
               + " At 480×640 reading the images is most of the cost; a full-size SigLIP tower "
               "on one core costs seconds, which suits gating at a few Hz, not the control loop.\n")
    out.append("| detector | three cameras at | input | median | p99 | calls |\n|---|---|---|---|---|---|")
    for r in rows:
        out.append(f"| {r['detector']} | {r['cameras']} | {r['input']} | {r['median_ms']:,.2f} ms | "
                   f"{r['p99_ms']:,.2f} ms | {r['calls']} |")
    out.append("")
    return out


FLEET_TITLE = "A fleet on Ray Serve, on loopback"
FLEET_SPEEDUP = 1.5


def fleet_rows(seqrun):
    """`seqrun bench fleet --json`: starts examples/fleet/serve_vla.py per configuration."""
    return json.loads(run([seqrun, "bench", "fleet", "--json"], capture_output=True, text=True).stdout)


def fleet_targets(rows):
    """(target, figure, met) of the fleet: p99 at 8 robots lower with 2 replicas than with 1,
    and batching raising throughput at 8 robots by at least FLEET_SPEEDUP."""
    at = {(r["replicas"], r["batching"], r["robots"]): r for r in rows}
    out = []
    for batching in (False, True):
        one, two = at.get((1, batching, 8)), at.get((2, batching, 8))
        if one and two:
            out.append((f"fleet: p99 latency at 8 robots lower with 2 replicas than with 1 "
                        f"({'with' if batching else 'without'} batching)",
                        f"{two['p99_ms']:.0f} ms vs {one['p99_ms']:.0f} ms", two["p99_ms"] < one["p99_ms"]))
    for replicas in (1, 2):
        plain, batched = at.get((replicas, False, 8)), at.get((replicas, True, 8))
        if plain and batched:
            r = batched["per_second"] / plain["per_second"]
            out.append((f"fleet: batching raises throughput at 8 robots ≥ {FLEET_SPEEDUP}× "
                        f"({replicas} replica{'s' if replicas > 1 else ''})",
                        f"{r:.2f}× ({plain['per_second']:.1f}/s → {batched['per_second']:.1f}/s)",
                        r >= FLEET_SPEEDUP))
    return out


def fleet_section(rows, date):
    out = [f"## {FLEET_TITLE}\n"]
    out.append(f"`seqrun bench fleet` on {date}: for each configuration it starts "
               "`examples/fleet/serve_vla.py` (a local Ray, the `Policy` deployment with that many "
               "replicas, `@serve.batch(max_batch_size=8, batch_wait_timeout_s=0.01)` or batches of "
               "one, behind the openpi-protocol gateway), then 1, 2, 4 and 8 robots ask it at once "
               "through the engine's openpi adapter for 6 s after a second of warm-up, each asking "
               "again as soon as its reply came (the load of pipelined inference). Cost model, "
               "stated: 60 ms per batch plus 8 ms per observation in it, one batch at a time per "
               "replica (`asyncio.sleep`, as a GPU's time). Each observation: 14 state values and "
               "three 48×64 cameras. Latency is the robot's, request to reply: the model's time, "
               "the queue, the gateway and Ray's two hops.\n")
    for name, value, ok in fleet_targets(rows):
        out.append(f"- {name}: {value}, {verdict(ok)}")
    out.append("")
    out.append("| replicas | batching | robots | inferences/s | p50 | p99 | mean batch | faults |\n"
               "|---|---|---|---|---|---|---|---|")
    for r in rows:
        out.append(f"| {r['replicas']} | {'yes' if r['batching'] else 'no'} | {r['robots']} | "
                   f"{r['per_second']:.1f} | {r['p50_ms']:.0f} ms | {r['p99_ms']:.0f} ms | "
                   f"{r['mean_batch']:.2f} | {r['faults']} |")
    out.append("")
    out.append("A replica without batching serves one robot at its cost (68 ms: about 13 inferences/s "
               "whatever the number of robots), so its latency grows with the queue; a second "
               "replica halves the queue. With batching a replica answers several robots for little "
               "more than one, but the robots fall into groups (a group's requests come back while "
               "another's batch runs), so a replica's batches hold about half its robots, and Serve's router, spreading requests over two replicas, makes them smaller still.\n")
    return out


def splice_targets(path, rows, prefix="fleet:"):
    """Replaces the rows of the Targets table of the Markdown file at `path` whose target starts
    with `prefix`, where the first of them stood (or at the table's end)."""
    with open(path) as f:
        lines = f.read().split("\n")
    start = lines.index("## Targets")
    head = next(i for i in range(start, len(lines)) if lines[i].startswith("| target |"))
    end = next(i for i in range(head, len(lines)) if not lines[i].startswith("|"))
    old = [i for i in range(head, end) if lines[i].startswith("| " + prefix)]
    at = old[0] if old else end
    new = [f"| {n} | {v} | {verdict(ok)} |" for n, v, ok in rows]
    lines[head:end] = [line for i, line in enumerate(lines[head:at], head) if i not in old] + new + \
        [line for i, line in enumerate(lines[at:end], at) if i not in old]
    with open(path, "w") as f:
        f.write("\n".join(lines))


def splice(path, title, lines):
    """Replaces the section `title` of the Markdown file at `path` (or appends it)."""
    with open(path) as f:
        text = f.read()
    head = "## " + title
    start = text.find(head)
    section = "\n".join(lines)
    if start < 0:
        text = text.rstrip("\n") + "\n\n" + section
    else:
        end = text.find("\n## ", start + len(head))
        text = text[:start] + section + ("" if end < 0 else text[end:])
    with open(path, "w") as f:
        f.write(text.rstrip("\n") + "\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", choices=["parallel", "accuracy", "detector", "fleet"],
                    help="run one study and replace its section of the file, keeping the rest")
    ap.add_argument("--no-shm", action="store_true", help="skip the shared-memory build")
    ap.add_argument("--out", default=os.path.join(ROOT, "BENCHMARKS.md"))
    args = ap.parse_args()

    if args.only == "parallel":
        run(["cargo", "build", "--release", "--locked"])
        seqrun = os.path.join(ROOT, "target", "release", "seqrun")
        rows = json.loads(run([seqrun, "bench", "parallel", "--seeds", "500", "--json"],
                              capture_output=True, text=True).stdout)
        splice(args.out, "Parallel arms on the simulator", parallel_section(rows, parallel_zenoh(seqrun)))
        print(f"updated {args.out}", file=sys.stderr)
        return
    if args.only == "accuracy":
        run(["cargo", "build", "--release", "--locked"])
        seqrun = os.path.join(ROOT, "target", "release", "seqrun")
        accuracy = json.loads(run([seqrun, "bench", "accuracy", "tasks/candy.yaml", "--seeds", "1000",
                                   "--json"], capture_output=True, text=True).stdout)
        splice(args.out, "Transition accuracy on the simulator", accuracy_section(accuracy))
        print(f"updated {args.out}", file=sys.stderr)
        return

    if args.only == "fleet":
        run(["cargo", "build", "--release", "--locked"])
        rows = fleet_rows(os.path.join(ROOT, "target", "release", "seqrun"))
        splice(args.out, FLEET_TITLE, fleet_section(rows, machine()["date"]))
        splice_targets(args.out, fleet_targets(rows))
        print(f"updated {args.out}", file=sys.stderr)
        return

    if args.only == "detector":
        rows = detector_rows()
        splice(args.out, DETECTOR_TITLE, detector_section(rows, machine()["date"]))
        splice_targets(args.out, detector_targets(rows), prefix="completion detector")
        print(f"updated {args.out}", file=sys.stderr)
        return

    if os.path.exists(FIGURES):
        os.remove(FIGURES)
    run(["cargo", "bench", "--locked", "--bench", "engine"])
    run(["cargo", "bench", "--locked", "--bench", "transport"])
    if not args.no_shm:
        run(["cargo", "bench", "--locked", "--bench", "transport", "--features", "shm"])
    run(["cargo", "build", "--release", "--locked"])
    seqrun = os.path.join(ROOT, "target", "release", "seqrun")
    stop = json.loads(
        run([seqrun, "bench", "stop", "tasks/candy.yaml", "--seeds", "200", "--json"],
            capture_output=True, text=True).stdout)
    accuracy = json.loads(
        run([seqrun, "bench", "accuracy", "tasks/candy.yaml", "--seeds", "1000", "--json"],
            capture_output=True, text=True).stdout)
    flow = json.loads(
        run([seqrun, "bench", "flow", "--seeds", "500", "--json"],
            capture_output=True, text=True).stdout)
    parallel = json.loads(
        run([seqrun, "bench", "parallel", "--seeds", "500", "--json"],
            capture_output=True, text=True).stdout)
    parallel_z = parallel_zenoh(seqrun)
    detector = detector_rows()
    fleet = fleet_rows(seqrun)
    f = load_figures()
    m = machine()

    def fig(group, name):
        return f.get((group, name))

    out = []
    w = out.append
    w("# seqrun benchmarks\n")
    w(f"Measured on {m['date']}: {m['cpu']}, {m['cores']} cores, Linux {m['kernel']}, "
      f"{m['rustc']}. The machine is shared, so repeated runs move by 10-30 %. A section measured "
      "again alone since (`--only`) gives its own date, and its Targets rows are of that run.\n")
    w("Regenerate everything (about 5 minutes, 10 more for the shared-memory build):\n")
    w("```sh\npython3 benches/report.py\n```\n")
    w("Each benchmark also runs alone: `cargo bench --bench engine`, `cargo bench --bench "
      "transport`, `cargo bench --bench transport --features shm`, `seqrun bench stop "
      "tasks/candy.yaml`, `seqrun bench accuracy tasks/candy.yaml`, `seqrun bench flow`, `seqrun bench parallel`, `seqrun bench fleet`, "
      "`RAYON_NUM_THREADS=1 cargo run --release --example detector_cost`. The cargo benchmarks use "
      "criterion for their estimates and then time each iteration on its own for the median "
      "and 99th percentile below.\n")

    # Targets.
    targets = []
    raw = fig("transport", "raw zenoh query/reply 452 KB")
    zen = fig("transport", "engine step, zenoh 452 KB")
    ws = fig("transport", "engine step, websocket (openpi) 452 KB")
    if raw and zen:
        r = zen["median_ns"] / raw["median_ns"]
        targets.append(("engine step ≤ 1.2× raw zenoh (452 KB)", f"{r:.2f}×", r <= 1.2,
                        "zenoh_vs_raw"))
    if ws and zen:
        r = zen["median_ns"] / ws["median_ns"]
        targets.append(("engine step ≤ 0.35× the websocket step (452 KB)", f"{r:.2f}×",
                        r <= 0.35, "zenoh_vs_websocket"))
    ov = fig("executor", "per inference, JSONL trace file")
    if ov:
        targets.append(("executor overhead ≤ 20 µs per inference (with a JSONL trace)",
                        fmt_time(ov["median_ns"]) + f" (p99 {fmt_time(ov['p99_ns'])})",
                        ov["median_ns"] <= 20_000, None))
    ep = fig("sim", "candy episodes, 8×8 images")
    if ep:
        targets.append(("≥ 10,000 candy episodes/s on one core", f"{ep['per_second']:,.0f}/s",
                        ep["per_second"] >= 10_000, "episodes"))
    comp = fig("compile", "10000 stages")
    if comp:
        targets.append(("10,000 stages compile in ≤ 100 ms", fmt_time(comp["median_ns"]),
                        comp["median_ns"] <= 100e6, None))
    for name, label in [("100000 stages", "100,000 stages"),
                        ("100000 stages, a rule each", "100,000 stages with a rule each")]:
        big = fig("compile", name)
        if big:
            targets.append((f"{label} check and compile in ≤ 5 s", fmt_time(big["median_ns"]),
                            big["median_ns"] <= 5e9, None))
    # `seqrun check` of the largest file in a process of its own: its time and its memory.
    check = fig("check", "100000 stages, a rule each (seqrun check)")
    rss = fig("check", "100000 stages, a rule each: peak resident MiB")
    if check:
        targets.append(("`seqrun check` of 100,000 stages with a rule each in ≤ 5 s",
                        fmt_time(check["median_ns"]), check["median_ns"] <= 5e9, None))
    if rss:
        mb = rss["value"] * 1.048576
        targets.append(("`seqrun check` of 100,000 stages with a rule each in ≤ 300 MB resident",
                        f"{mb:,.0f} MB", mb <= 300, None))
    s, p = stop["strategies"]
    ratio = s["late_median_ms"] / p["late_median_ms"]
    targets.append(("stop latency: ≥ 3× lower median with pipelining", f"{ratio:.2f}×",
                    ratio >= 3, "stop_latency"))
    targets.append(("stop latency: no more sequence errors with pipelining",
                    f"{p['early']} vs {s['early']}", p["early"] <= s["early"], None))
    met, _ = accuracy_met(accuracy)
    best = min(met, key=lambda r: r["late_mean_ms"], default=None)
    targets.append(("evidence gate, σ = 0.15 with 5 % dips: ≤ 0.1 % early, mean lateness ≤ 300 ms "
                    "pipelined",
                    f"{100 * early_rate(best):.2f}%, {best['late_mean_ms']:.0f} ms "
                    f"({best['name']})" if best else "no row", bool(met), "accuracy"))
    targets += [(n, v, ok, None) for n, v, ok in detector_targets(detector)]
    shm = fig("transport", "engine step, zenoh, shared memory 2.76 MB")
    if shm:
        targets.append(("same host, shared memory: 2.76 MB per step ≤ 0.5 ms",
                        fmt_time(shm["median_ns"]), shm["median_ns"] <= 0.5e6, "shm"))
    w("## Targets\n")
    targets += [(n, v, ok, None) for n, v, ok in fleet_targets(fleet)]
    w("| target | this run | |\n|---|---|---|")
    for name, value, ok, _ in targets:
        w(f"| {name} | {value} | {verdict(ok)} |")
    w("")
    missed = [(n, k) for n, _, ok, k in targets if not ok and k]
    if missed:
        w("### Why the missed targets are missed\n")
        w("What profiling found on 2026-12-13, when these targets were first missed; the "
          "figures of this run are the ones above.\n")
        for name, key in missed:
            w(f"**{name}.** {MISSES[key]}\n")

    # Transport.
    w("## One engine step over the wire, two processes on TCP loopback\n")
    w("A full engine step: the executor asks a null robot for an observation of three cameras, "
      "sends it to a VLA server in another process, which decodes it and answers a 50×14 chunk "
      "(no model), then gates the reply, traces it and executes it on the null robot. The "
      "websocket row is openpi's transport (one binary websocket message each way, the same "
      "MessagePack messages; tokio-tungstenite on both sides). Raw zenoh is one query/reply of "
      "the same bytes, one buffer shared from query to query, with no encoding or decoding: the "
      "floor. The step against a server that does not read the observation (it answers the "
      "same chunk without decoding) splits the step's cost between the engine and the server's "
      "decoding.\n")
    w("| | 452 KB median | p99 | 2.76 MB median | p99 |\n|---|---|---|---|---|")
    for what in ["raw zenoh query/reply", "engine step, zenoh",
                 "engine step, zenoh, server not reading it", "engine step, websocket (openpi)",
                 "raw zenoh query/reply, shared memory", "engine step, zenoh, shared memory"]:
        a = fig("transport", f"{what} 452 KB")
        b = fig("transport", f"{what} 2.76 MB")
        if not a or not b:
            continue
        w(f"| {what} | {fmt_time(a['median_ns'])} | {fmt_time(a['p99_ns'])} | "
          f"{fmt_time(b['median_ns'])} | {fmt_time(b['p99_ns'])} |")
    w("")

    # In-process.
    w("## In the engine\n")
    w("| | median | p99 |\n|---|---|---|")
    for group in ["compile", "executor", "wire"]:
        for (g, name), r in f.items():
            if g == group and "median_ns" in r:
                w(f"| {g}: {name} | {fmt_time(r['median_ns'])} | {fmt_time(r['p99_ns'])} |")
    for (g, name), r in f.items():
        if "per_second" in r:
            w(f"| {g}: {name} | {r['per_second']:,.0f} per second | |")
    w("")
    w("Compile times cover reading the YAML text, checking it and building the graph; they grow "
      "linearly with the number of stages. The executor figures are the time between two "
      "requests with a VLA and a robot that answer at once: everything the engine itself does "
      "per inference. Episodes run on virtual time on one thread with no trace sink; with 224×224 "
      "images the simulator's own image generation dominates.\n")

    # Stop latency.
    w("## Stop latency on the simulator\n")
    w(f"From the moment a stage's work is truly done (the simulator's ground truth) to the "
      f"robot's stop, `tasks/candy.yaml`, seeds 0..200, inference {stop['sim']['inference_ms']} ms, "
      f"control {stop['sim']['control_hz']} Hz, chunks of {stop['sim']['horizon']}. Command: "
      f"`seqrun bench stop tasks/candy.yaml`.\n")
    w("| | median | mean | p95 | sequence errors |\n|---|---|---|---|---|")
    for r in stop["strategies"]:
        w(f"| {r['name']} | {r['late_median_ms']:.0f} ms | {r['late_mean_ms']:.0f} ms | "
          f"{r['late_p95_ms']:.0f} ms | {r['early']} |")
    w("")

    # Accuracy.
    out.extend(accuracy_section(accuracy))
    out.extend(flow_section(flow, 500))
    out.extend(parallel_section(parallel, parallel_z))
    out.extend(detector_section(detector, m["date"]))
    out.extend(fleet_section(fleet, m["date"]))
    with open(args.out, "w") as fh:
        fh.write("\n".join(out))
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
