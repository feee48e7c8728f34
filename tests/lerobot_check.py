#!/usr/bin/env python3
"""Checks a LeRobot v3.0 dataset that `seqrun run --record DIR` wrote against the run's trace,
with pyarrow: every file, column, dtype, shape and count, and the labels against ground truth.

    python3 tests/lerobot_check.py DATASET TRACE [--partial | --per-run]

--partial: the run was killed; the dataset holds the episodes finished before (checked as
above), and nothing of the one that was running.
--per-run: recorded with `--record-episodes run`: one episode, the task's description its
task, the stage attempts its subtasks (LeRobot's `meta/subtasks.parquet`, per-frame
`subtask_index`, per-episode `subtask_names` / `subtask_start_frames` / `subtask_end_frames`
and their times), checked against the trace's attempts.

Both: `meta/stats.json` holds, for every feature, what numpy computes from the frames.
"""

import io
import json
import os
import sys
import traceback

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq


class CheckFailed(Exception):
    """A property of the dataset that does not hold."""


def check(ok, why=None):
    """The dataset's property `ok` holds, else `CheckFailed` with `why`: never `assert`, which
    `python -O` removes."""
    if not ok:
        raise CheckFailed(why)


def attempts(trace, period_ms):
    """Stage attempts from the trace: prompt, the control steps recorded for it (their end
    times), truth time. In sequence, an attempt's steps are the ones it executed; in a parallel
    region, every control step of the robot while it ran (from its start to its stop), whichever
    branch's rows moved the robot then."""
    out, cur, finished = [], {}, []
    region = any(e["event"] == "fork" for e in trace)
    # Each action takes one control period; the chunk's event comes at its end.
    times = lambda e: [round(e["t_ms"] - (e["steps"] - 1 - j) * period_ms, 6) for j in range(e["steps"])]  # noqa: E731
    steps = sorted({t for e in trace if e["event"] == "actions" for t in times(e)})
    for e in trace:
        ev, branch = e["event"], e.get("branch")
        a = cur.get(branch)
        if ev == "stage_started":
            a = {"stage": e["stage"], "prompt": e["prompt"], "steps": [], "done_at": None,
                 "from": e["t_ms"], "to": None, "n": len(out)}
            cur[branch] = a
            out.append(a)
        elif ev == "actions" and a is not None and not region:
            a["steps"] += times(e)
        elif ev == "truth" and e["what"] == "complete" and a is not None and e["stage"] == a["stage"]:
            a["done_at"] = e["t_ms"]
        elif ev == "stop" and a is not None and a["to"] is None:
            a["to"] = e["t_ms"]
        elif ev == "transition" and a is not None:
            if a["to"] is None:
                a["to"] = e["t_ms"]
            finished.append(a)
            cur.pop(branch, None)
    end = trace[-1]["t_ms"] if trace else 0.0
    for a in out:
        if region:
            to = end if a["to"] is None else a["to"]
            a["steps"] = [t for t in steps if a["from"] < t <= to]
    # Episodes are written as attempts end.
    order = {id(a): k for k, a in enumerate(finished)}
    out.sort(key=lambda a: order.get(id(a), len(order)))
    return out, finished


def period_ms(info):
    """The control period, read from the dataset: every executed row is a frame here, so the
    frame rate is the control rate."""
    return 1000.0 / info["fps"]


def check_stats(root, table, features):
    """meta/stats.json against the frames: per feature min, max, mean, std (numpy's, ddof 0)
    and count; images per channel in [0, 1], shaped [3][1][1]."""
    import numpy as np
    from PIL import Image

    stats = json.load(open(f"{root}/meta/stats.json"))
    n = table.num_rows
    check(set(stats) == set(table.column_names), (sorted(stats), table.column_names))
    for name in table.column_names:
        st = stats[name]
        check(st["count"] == [n], (name, st["count"]))
        kind = features[name]["dtype"]
        if kind == "string":
            check(set(st) == {"count"}, (name, st))
            continue
        col = table.column(name).to_pylist()
        if kind == "image":
            px = np.stack([np.asarray(Image.open(io.BytesIO(c["bytes"])), dtype=np.float64) / 255.0
                           for c in col]).reshape(-1, 3)
            want = {"min": px.min(0), "max": px.max(0), "mean": px.mean(0), "std": px.std(0)}
            got = {k: np.asarray(st[k], dtype=np.float64).reshape(3) for k in want}
        else:
            a = np.asarray(col, dtype=np.float64).reshape(n, -1)
            want = {"min": a.min(0), "max": a.max(0), "mean": a.mean(0), "std": a.std(0)}
            got = {k: np.asarray(st[k], dtype=np.float64) for k in want}
        for k in want:
            same = got[k].shape == want[k].shape and np.allclose(got[k], want[k], rtol=1e-9, atol=1e-9)
            check(same, (name, k, got[k], want[k]))


def check_per_run(root, trace, table, info):
    """One episode for the run: a frame per control step recorded (in a parallel region the
    earliest-started running attempt's), each stage attempt a subtask spanning its frames."""
    all_attempts, _ = attempts(trace, period_ms(info))
    # In the order they started (attempts() returns them as they were written).
    started = sorted((a for a in all_attempts if a["steps"]), key=lambda a: a["n"])
    steps = sorted({t for a in started for t in a["steps"]})
    n = table.num_rows
    check(n == len(steps) == info["total_frames"], (n, len(steps)))
    at = {t: i for i, t in enumerate(steps)}
    owner = [None] * n
    for k, a in enumerate(started):
        for t in a["steps"]:
            if owner[at[t]] is None:
                owner[at[t]] = k
    subtasks = pd.read_parquet(f"{root}/meta/subtasks.parquet")
    check(subtasks.index.name == "subtask", subtasks)
    check(list(subtasks["subtask_index"]) == list(range(len(subtasks))))
    prompts = list(dict.fromkeys(a["prompt"] for a in started))
    check(list(subtasks.index) == prompts, (list(subtasks.index), prompts))
    rows = table.to_pydict()
    # As LeRobot reads it: a frame's subtask is the index entry at its subtask_index.
    got = [subtasks.iloc[i].name for i in rows["subtask_index"]]
    check(got == [started[k]["prompt"] for k in owner])
    tasks = pd.read_parquet(f"{root}/meta/tasks.parquet")
    check(len(tasks) == 1 and set(rows["task_index"]) == {0}, tasks)
    eps = pd.read_parquet(f"{root}/meta/episodes/chunk-000/file-000.parquet")
    check(len(eps) == 1, eps)
    ep = eps.iloc[0]
    check(list(ep["tasks"]) == [tasks.index[0]])
    check(ep["length"] == n and (ep["dataset_from_index"], ep["dataset_to_index"]) == (0, n))
    names = list(ep["subtask_names"])
    starts, ends = list(ep["subtask_start_frames"]), list(ep["subtask_end_frames"])
    check(names == [a["prompt"] for a in started], names)
    check(starts == [at[min(a["steps"])] for a in started], starts)
    check(ends == [at[max(a["steps"])] for a in started], ends)
    fps = info["fps"]
    check(list(ep["subtask_start_times"]) == [s / fps for s in starts])
    check(list(ep["subtask_end_times"]) == [e / fps for e in ends])
    # In a sequence the subtasks tile the episode: each starts right after the one before.
    if not any(e["event"] == "fork" for e in trace):
        check(starts[0] == 0 and ends[-1] == n - 1)
        check(all(s == e + 1 for s, e in zip(starts[1:], ends)), (starts, ends))
    check(rows["frame_index"] == list(range(n)) and rows["index"] == list(range(n)))
    print(f"lerobot_check: ok, 1 episode of {len(names)} subtasks, {n} frames")


def main():
    root, trace_path = sys.argv[1], sys.argv[2]
    partial = "--partial" in sys.argv
    trace = [json.loads(l) for l in open(trace_path) if l.strip()]
    if "--per-run" in sys.argv:
        info = json.load(open(f"{root}/meta/info.json"))
        table = ds.dataset(f"{root}/data", format="parquet").to_table()
        check_stats(root, table, info["features"])
        check_per_run(root, trace, table, info)
        return
    info = json.load(open(f"{root}/meta/info.json"))
    all_attempts, finished = attempts(trace, period_ms(info))
    expected = [a for a in (finished if partial else all_attempts) if a["steps"]]
    check(info["codebase_version"] == "v3.0", info)
    if partial and info["total_episodes"] == len(expected) - 1:
        # Killed between the trace's last transition and the write of its episode.
        expected = expected[:-1]
    check(info["total_episodes"] == len(expected), (info["total_episodes"], len(expected)))
    features = info["features"]
    cams = [k for k in features if k.startswith("observation.images.")]
    check(len(cams) == 3, cams)

    table = ds.dataset(f"{root}/data", format="parquet").to_table()
    n = table.num_rows
    check(n == info["total_frames"] == sum(len(a["steps"]) for a in expected), (n, info["total_frames"]))
    dof = features["observation.state"]["shape"][0]
    schema = table.schema
    for col in ["observation.state", "action"]:
        t = schema.field(col).type
        check(pa.types.is_fixed_size_list(t) and t.list_size == dof and t.value_type == pa.float32(), (col, t))
    for col in ["frame_index", "episode_index", "index", "task_index", "subtask.in_progress"]:
        check(schema.field(col).type == pa.int64(), col)
    check(schema.field("timestamp").type == pa.float32())
    check(schema.field("subtask.label_source").type == pa.string())
    from PIL import Image  # installed with openpi-client

    for cam in cams:
        t = schema.field(cam).type
        check(pa.types.is_struct(t) and t.field("bytes").type == pa.binary(), (cam, t))
        h, w, c = features[cam]["shape"]
        first = table.column(cam)[0].as_py()
        img = Image.open(io.BytesIO(first["bytes"]))
        check(img.format == "PNG" and img.size == (w, h) and img.mode == "RGB", (cam, img))

    tasks = pq.read_table(f"{root}/meta/tasks.parquet").to_pylist()
    task_of = {t["task_index"]: t["task"] for t in tasks}
    # As LeRobot's loader reads it: a DataFrame indexed by the task string, the task of a frame
    # being the index entry at its task_index (`meta.tasks.iloc[task_index].name`).
    frame = pd.read_parquet(f"{root}/meta/tasks.parquet")
    check(frame.index.name == "task", frame)
    check(list(frame["task_index"]) == list(range(len(frame))), frame)
    lerobot_task = {i: frame.iloc[i].name for i in range(len(frame))}
    check(lerobot_task == task_of, (lerobot_task, task_of))
    episodes = pq.read_table(f"{root}/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    check([e["episode_index"] for e in episodes] == list(range(len(expected))))
    rows = table.to_pydict()
    check(rows["index"] == list(range(n)))
    start = 0
    for ep, att in zip(episodes, expected):
        k = ep["episode_index"]
        length = len(att["steps"])
        check(ep["length"] == length and ep["tasks"] == [att["prompt"]], (ep, att["prompt"]))
        check((ep["dataset_from_index"], ep["dataset_to_index"]) == (start, start + length))
        sl = slice(start, start + length)
        check(set(rows["episode_index"][sl]) == {k})
        check(rows["frame_index"][sl] == list(range(length)))
        check(all(abs(t - i / info["fps"]) < 1e-6 for i, t in enumerate(rows["timestamp"][sl])))
        check({task_of[t] for t in rows["task_index"][sl]} == {att["prompt"]})
        check({lerobot_task[t] for t in rows["task_index"][sl]} == {att["prompt"]})
        labels = rows["subtask.in_progress"][sl]
        check(set(rows["subtask.label_source"][sl]) == {"truth"})
        # 1…1 0…0, switching right after the step that finished the work (ground truth).
        if att["done_at"] is None:
            want = [1] * length
        else:
            ones = sum(1 for t in att["steps"] if t <= att["done_at"] + 1e-6)
            want = [1] * ones + [0] * (length - ones)
        check(labels == want, (att["stage"], labels, want))
        start += length
    check_stats(root, table, features)
    print(f"lerobot_check: ok, {len(episodes)} episodes, {n} frames")


if __name__ == "__main__":
    # pyarrow's thread pools can abort the interpreter's teardown after the check has passed
    # ("terminate called without an active exception", apache/arrow#34314): the verdict is
    # printed and flushed, then the process leaves without that teardown.
    try:
        main()
        code = 0
    except Exception:
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
