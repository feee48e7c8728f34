"""What the ALOHA driver and expert share: msgpack with numpy as openpi packs it, zenoh config."""

import json

import msgpack
import numpy as np
import zenoh


def pack_numpy(obj):
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot pack {type(obj)}")


def unpack_numpy(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    return obj


def packb(obj):
    return msgpack.packb(obj, default=pack_numpy)


def unpackb(data):
    return msgpack.unpackb(data, object_hook=unpack_numpy) if data else {}


def zenoh_session(listen, connect):
    """A peer that listens and connects only where told, with multicast scouting off."""
    conf = zenoh.Config.from_json5(
        json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}}, "listen": {"endpoints": []}})
    )
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(conf)
