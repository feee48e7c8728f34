#!/usr/bin/env python3
"""Checks a LeRobot v3.0 dataset that `seqrun run --record DIR` wrote against the run's trace,
with pyarrow: every file, column, dtype, shape and count, and the labels against ground truth.

    python3 tests/lerobot_check.py DATASET TRACE [--partial]

--partial: the run was killed; the dataset holds the episodes finished before (checked as
above), and nothing of the one that was running.
"""

import io
import json
import sys

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq


def attempts(trace):
    """Stage attempts from the trace: prompt, the control steps recorded for it (their end
    times), truth time. In sequence, an attempt's steps are the ones it executed; in a parallel
    region, every control step of the robot while it ran (from its start to its stop), whichever
    branch's rows moved the robot then."""
    out, cur, finished = [], {}, []
    region = any(e["event"] == "fork" for e in trace)
    # Each action takes one control period (20 ms); the chunk's event comes at its end.
    times = lambda e: [round(e["t_ms"] - (e["steps"] - 1 - j) * 20.0, 6) for j in range(e["steps"])]  # noqa: E731
    steps = sorted({t for e in trace if e["event"] == "actions" for t in times(e)})
    for e in trace:
        ev, branch = e["event"], e.get("branch")
        a = cur.get(branch)
        if ev == "stage_started":
            a = {"stage": e["stage"], "prompt": e["prompt"], "steps": [], "done_at": None,
                 "from": e["t_ms"], "to": None}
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


def main():
    root, trace_path = sys.argv[1], sys.argv[2]
    partial = "--partial" in sys.argv
    trace = [json.loads(l) for l in open(trace_path) if l.strip()]
    all_attempts, finished = attempts(trace)
    expected = [a for a in (finished if partial else all_attempts) if a["steps"]]
    info = json.load(open(f"{root}/meta/info.json"))
    assert info["codebase_version"] == "v3.0", info
    if partial and info["total_episodes"] == len(expected) - 1:
        # Killed between the trace's last transition and the write of its episode.
        expected = expected[:-1]
    assert info["total_episodes"] == len(expected), (info["total_episodes"], len(expected))
    features = info["features"]
    cams = [k for k in features if k.startswith("observation.images.")]
    assert len(cams) == 3, cams

    table = ds.dataset(f"{root}/data", format="parquet").to_table()
    n = table.num_rows
    assert n == info["total_frames"] == sum(len(a["steps"]) for a in expected), (n, info["total_frames"])
    dof = features["observation.state"]["shape"][0]
    schema = table.schema
    for col in ["observation.state", "action"]:
        t = schema.field(col).type
        assert pa.types.is_fixed_size_list(t) and t.list_size == dof and t.value_type == pa.float32(), (col, t)
    for col in ["frame_index", "episode_index", "index", "task_index", "subtask.in_progress"]:
        assert schema.field(col).type == pa.int64(), col
    assert schema.field("timestamp").type == pa.float32()
    assert schema.field("subtask.label_source").type == pa.string()
    from PIL import Image  # installed with openpi-client

    for cam in cams:
        t = schema.field(cam).type
        assert pa.types.is_struct(t) and t.field("bytes").type == pa.binary(), (cam, t)
        h, w, c = features[cam]["shape"]
        first = table.column(cam)[0].as_py()
        img = Image.open(io.BytesIO(first["bytes"]))
        assert img.format == "PNG" and img.size == (w, h) and img.mode == "RGB", (cam, img)

    tasks = pq.read_table(f"{root}/meta/tasks.parquet").to_pylist()
    task_of = {t["task_index"]: t["task"] for t in tasks}
    # As LeRobot's loader reads it: a DataFrame indexed by the task string, the task of a frame
    # being the index entry at its task_index (`meta.tasks.iloc[task_index].name`).
    frame = pd.read_parquet(f"{root}/meta/tasks.parquet")
    assert frame.index.name == "task", frame
    assert list(frame["task_index"]) == list(range(len(frame))), frame
    lerobot_task = {i: frame.iloc[i].name for i in range(len(frame))}
    assert lerobot_task == task_of, (lerobot_task, task_of)
    episodes = pq.read_table(f"{root}/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in episodes] == list(range(len(expected)))
    rows = table.to_pydict()
    assert rows["index"] == list(range(n))
    start = 0
    for ep, att in zip(episodes, expected):
        k = ep["episode_index"]
        length = len(att["steps"])
        assert ep["length"] == length and ep["tasks"] == [att["prompt"]], (ep, att["prompt"])
        assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (start, start + length)
        sl = slice(start, start + length)
        assert set(rows["episode_index"][sl]) == {k}
        assert rows["frame_index"][sl] == list(range(length))
        assert all(abs(t - i / info["fps"]) < 1e-6 for i, t in enumerate(rows["timestamp"][sl]))
        assert {task_of[t] for t in rows["task_index"][sl]} == {att["prompt"]}
        assert {lerobot_task[t] for t in rows["task_index"][sl]} == {att["prompt"]}
        labels = rows["subtask.in_progress"][sl]
        assert set(rows["subtask.label_source"][sl]) == {"truth"}
        # 1…1 0…0, switching right after the step that finished the work (ground truth).
        if att["done_at"] is None:
            want = [1] * length
        else:
            ones = sum(1 for t in att["steps"] if t <= att["done_at"] + 1e-6)
            want = [1] * ones + [0] * (length - ones)
        assert labels == want, (att["stage"], labels, want)
        start += length
    print(f"lerobot_check: ok, {len(episodes)} episodes, {n} frames")


if __name__ == "__main__":
    main()
