#!/usr/bin/env python3
"""The README's and the book's ALOHA tables, made from the results files `demo.py --results`
wrote (`examples/aloha_sim/results/`), never typed by hand.

A table's place in a Markdown file is marked by a comment naming the files it shows:

    <!-- results: transfer-*-100-119.json -->
    ...the table, rewritten...
    <!-- /results -->

(`<!-- fits: fit-*.json -->` ... `<!-- /fits -->` for the fits' held-out figures.)

    python3 examples/aloha_sim/tables.py           # rewrites the tables of README.md and the book
    python3 examples/aloha_sim/tables.py --check   # exits 1 where a table differs from its files

One row per file (sorted by name): the gate, the seeds, the timing stream, success (seqrun's
outcome and the task's goal at the run's end), the judge's verdicts, the lateness of the stages
said done, and, beside them, how many runs saw the env's highest staged reward (gym-aloha's
`is_success`, which is not success here).
"""

import argparse
import glob
import json
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
RESULTS = os.path.join(HERE, "results")
FILES = [os.path.join(ROOT, "README.md"), os.path.join(ROOT, "docs", "book", "src", "aloha.md")]
MARK = re.compile(r"(<!-- (?P<kind>results|fits): (?P<glob>\S+) -->\n)(?P<body>.*?)(<!-- /(?P=kind) -->)", re.S)


def gate_name(r):
    gate = r["gate"]
    if gate == "detector":
        gate = f"detector over {'openpi' if r.get('vla') == 'openpi' else 'zenoh'}"
    return gate


def seeds(r):
    s = r["seeds"]
    return f"{s[0]}–{s[-1]}" if len(s) > 1 else str(s[0])


def ms(v):
    return "–" if v is None else f"{v:,.0f} ms"


def load(pattern, what):
    """The files of RESULTS matching `pattern`, sorted by name, each (path, its JSON)."""
    paths = sorted(glob.glob(os.path.join(RESULTS, pattern)))
    if not paths:
        raise SystemExit(f"tables.py: no {what} matches {pattern}")
    for path in paths:
        with open(path) as f:
            yield path, json.load(f)


def table(pattern):
    rows = ["| gate | seeds | timing | success | early | late | missed | lateness mean | p95 | highest reward 4 | file |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for path, r in load(pattern, "results file"):
        s = r["summary"]
        name = os.path.relpath(path, HERE)
        rows.append(f"| {gate_name(r)} | {seeds(r)}{' (held out)' if r.get('held_out') else ''} | {r['timing_seed']} "
                    f"| {s['success']}/{s['runs']} | {s['early']} | {s['late']} | {s['missed']} "
                    f"| {ms(s['lateness_mean_ms'])} | {ms(s['lateness_p95_ms'])} | {s['max_reward_4']}/{s['runs']} "
                    f"| `{name}` |")
    return "\n".join(rows) + "\n"


def fits(pattern):
    """The held-out figures of the fits `train.py` reported (`seqrun head fit --report`), per
    prompt, beside the paper's Table I."""
    rows = ["| detector | prompt | held-out frames | accuracy | entropy (bits) | KS | fitted in |",
            "|---|---|---|---|---|---|---|"]
    for _, r in load(pattern, "fit report"):
        held = r["held_out"] or {"prompts": {}, "overall": None}
        for prompt, p in held["prompts"].items():
            m = p["figures"]
            rows.append(f"| `{r['detector']}` | {prompt} | {p['frames']:,} | {m['accuracy']:.4f} | "
                        f"{m['entropy_bits']:.2f} | {m['ks']:.4f} | {r['seconds']:,.0f} s |")
    rows.append("| the paper's Table I (SeqVLA-J, candy) | | | | 0.79 overall | 0.52–0.85 per subtask, 0.72 overall | |")
    return "\n".join(rows) + "\n"


def render(text):
    make = {"results": table, "fits": fits}
    return MARK.sub(lambda m: m.group(1) + make[m.group("kind")](m.group("glob")) + m.group(5), text)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="exit 1 where a table differs from its results files")
    ap.add_argument("files", nargs="*", help="the Markdown files [default: README.md and the book's aloha.md]")
    args = ap.parse_args()
    stale = []
    for path in args.files or FILES:
        with open(path) as f:
            text = f.read()
        new = render(text)
        if new != text:
            stale.append(os.path.relpath(path, ROOT))
            if not args.check:
                with open(path, "w") as f:
                    f.write(new)
    if args.check and stale:
        print(f"tables.py: the ALOHA tables of {', '.join(stale)} differ from their results files: run "
              "`python3 examples/aloha_sim/tables.py`", file=sys.stderr)
        return 1
    if not args.check:
        print(f"tables.py: rewrote {', '.join(stale) or 'nothing'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
