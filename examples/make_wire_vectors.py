#!/usr/bin/env python3
"""Regenerates the wire-format test vectors under tests/wire/ with Python's msgpack and numpy.

The arrays are packed the way openpi's msgpack_numpy does (bin marker keys, dtype as str), so
the Rust side is tested against the bytes a real openpi policy server sends.

    python3 examples/make_wire_vectors.py        # needs: pip install msgpack numpy
"""

import json
import pathlib

import msgpack
import numpy as np

OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "wire"


def pack_numpy(obj):
    """msgpack `default=` hook: ndarrays and numpy scalars as msgpack_numpy writes them."""
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj)}")


def packb(obj):
    return msgpack.packb(obj, default=pack_numpy)


def images(shape):
    n = int(np.prod(shape))
    return {
        name: (np.arange(n, dtype=np.uint32) * (k + 3) % 251).astype(np.uint8).reshape(shape)
        for k, name in enumerate(["cam_high", "cam_left_wrist", "cam_right_wrist"])
    }


def state():
    return (np.arange(14, dtype=np.float32) * np.float32(0.125) - np.float32(0.5)).astype(np.float32)


def actions(h, dtype=np.float32, dof=14):
    return (np.sin(np.arange(h * dof, dtype=np.float64) * 0.01)).astype(dtype).reshape(h, dof)


vectors = []


def vector(name, obj, **expect):
    data = obj if isinstance(obj, bytes) else packb(obj)
    (OUT / name).write_bytes(data)
    vectors.append({"file": name, **expect})


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    for old in OUT.glob("*.msgpack"):
        old.unlink()
    vectors.clear()

    for layout, shape in [("chw", (3, 8, 8)), ("hwc", (6, 4, 3))]:
        imgs = images(shape)
        vector(
            f"observation_{layout}.msgpack",
            {"state": state(), "images": imgs, "prompt": "Pick up the kinder"},
            kind="observation",
            prompt="Pick up the kinder",
            state=[float(x) for x in state()],
            images={k: {"shape": list(v.shape), "sum": int(v.astype(np.uint64).sum())} for k, v in imgs.items()},
        )

    a = actions(50)
    vector(
        "reply_f4.msgpack",
        {"actions": a, "p": 0.93, "policy_timing": {"infer_ms": 41.5, "steps": 10}},
        kind="reply",
        p=0.93,
        horizon=50,
        first=[float(x) for x in a[0]],
        extra={"policy_timing": {"infer_ms": 41.5, "steps": 10}},
        reencode=True,
    )
    a8 = actions(10, np.float64)
    vector("reply_f8.msgpack", {"actions": a8, "p": 0.05}, kind="reply", p=0.05, horizon=10,
           first=[float(np.float32(x)) for x in a8[0]], extra={})
    vector("reply_p_numpy_scalar.msgpack", {"actions": actions(4), "p": np.float32(0.125)}, kind="reply",
           p=0.125, horizon=4, first=[float(x) for x in actions(4)[0]], extra={})
    vector("reply_p_0d_array.msgpack", {"actions": actions(4), "p": np.array(0.25, dtype=np.float64)}, kind="reply",
           p=0.25, horizon=4, first=[float(x) for x in actions(4)[0]], extra={})
    vector("reply_p_integer.msgpack", {"actions": actions(2), "p": 1}, kind="reply", p=1.0, horizon=2,
           first=[float(x) for x in actions(2)[0]], extra={})
    # Named outputs beside p (control flow: `next` rules and any-order groups read them).
    vector("reply_outputs.msgpack", {"actions": actions(4), "p": 0.3, "outputs": {"bowl_full": 0.82, "kinder": 0.1}},
           kind="reply", p=0.3, horizon=4, first=[float(x) for x in actions(4)[0]], extra={},
           outputs={"bowl_full": 0.82, "kinder": 0.1}, reencode=True)
    vector("reply_outputs_numpy.msgpack",
           {"actions": actions(4), "p": 0.6, "outputs": {"missing": np.float32(0.25), "snickers": 1},
            "policy_timing": {"infer_ms": 12.0}},
           kind="reply", p=0.6, horizon=4, first=[float(x) for x in actions(4)[0]],
           extra={"policy_timing": {"infer_ms": 12.0}}, outputs={"missing": 0.25, "snickers": 1.0})

    # Actions only, as openpi's servers answer: `p` comes from a detector in the engine.
    vector("reply_actions_only.msgpack", {"actions": actions(3)}, kind="reply", p=None, horizon=3,
           first=[float(x) for x in actions(3)[0]], extra={})

    nan = actions(5)
    nan[2, 3] = np.nan
    inf = actions(5)
    inf[0, 0] = np.inf
    str_keys = {"__ndarray__": True, "data": actions(2).tobytes(), "dtype": "<f4", "shape": [2, 14]}
    bad = [
        ("bad_not_msgpack.msgpack", b"\xc1 this is not msgpack", "$"),
        ("bad_truncated.msgpack", packb({"actions": actions(50), "p": 0.5})[:-100], "$"),
        ("bad_trailing_bytes.msgpack", packb({"actions": actions(2), "p": 0.5}) + b"\x00", "$"),
        ("bad_not_a_map.msgpack", [1, 2, 3], "$"),
        ("bad_nan_action.msgpack", {"actions": nan, "p": 0.5}, "actions"),
        ("bad_inf_action.msgpack", {"actions": inf, "p": 0.5}, "actions"),
        ("bad_p_above_one.msgpack", {"actions": actions(2), "p": 1.5}, "p"),
        ("bad_p_negative.msgpack", {"actions": actions(2), "p": -0.1}, "p"),
        ("bad_p_nan.msgpack", {"actions": actions(2), "p": float("nan")}, "p"),
        ("bad_p_string.msgpack", {"actions": actions(2), "p": "0.5"}, "p"),
        ("bad_missing_actions.msgpack", {"p": 0.5}, "actions"),
        ("bad_wrong_dof.msgpack", {"actions": actions(3, dof=7), "p": 0.5}, "actions.shape"),
        ("bad_one_dimension.msgpack", {"actions": actions(2).reshape(-1), "p": 0.5}, "actions.shape"),
        ("bad_int_dtype.msgpack", {"actions": actions(2).astype(np.int64), "p": 0.5}, "actions.dtype"),
        ("bad_data_length.msgpack", {"actions": {b"__ndarray__": True, b"data": b"\x00" * 10, b"dtype": "<f4",
                                                 b"shape": [2, 14]}, "p": 0.5}, "actions.data"),
        ("bad_str_marker_keys.msgpack", {"actions": str_keys, "p": 0.5}, "actions.__ndarray__"),
        ("bad_outputs_not_a_map.msgpack", {"actions": actions(2), "p": 0.5, "outputs": [0.5]}, "outputs"),
        ("bad_output_string.msgpack", {"actions": actions(2), "p": 0.5, "outputs": {"bowl_full": "high"}},
         "outputs.bowl_full"),
        ("bad_output_nan.msgpack", {"actions": actions(2), "p": 0.5, "outputs": {"missing": float("nan")}},
         "outputs.missing"),
    ]
    for name, obj, field in bad:
        vector(name, obj, kind="bad_reply", field=field)

    # Robot homing: the whole pose (v1), or one arm (`dims`, optional: a driver that does not
    # know it homes the whole pose, which holds the other arm where it was).
    pose = state()
    vector("home.msgpack", {"pose": pose}, kind="home", pose=[float(x) for x in pose], dims=None)
    vector("home_dims.msgpack", {"pose": pose, "dims": list(range(7, 14))}, kind="home",
           pose=[float(x) for x in pose], dims=list(range(7, 14)))
    for name, obj, field in [
        ("bad_home_dims_out_of_range.msgpack", {"pose": pose, "dims": [0, 14]}, "dims"),
        ("bad_home_dims_negative.msgpack", {"pose": pose, "dims": [-1]}, "dims"),
        ("bad_home_dims_not_a_list.msgpack", {"pose": pose, "dims": "left"}, "dims"),
        ("bad_home_missing_pose.msgpack", {"dims": [0, 1]}, "pose"),
    ]:
        vector(name, obj, kind="bad_home", field=field)

    (OUT / "vectors.json").write_text(json.dumps(vectors, indent=1) + "\n")
    print(f"wrote {len(vectors)} vectors to {OUT}")


if __name__ == "__main__":
    main()
