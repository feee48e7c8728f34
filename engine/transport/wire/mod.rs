//! Wire format v1: MessagePack with openpi's `msgpack_numpy` array encoding.
//!
//! An ndarray is a map of four entries whose keys are msgpack **bin**: `__ndarray__: true`,
//! `data: <C-order bytes>`, `dtype: <str>` and `shape: [ints]`; a numpy scalar is
//! `{__npgeneric__: true, data: <number>, dtype: <str>}`. Messages are maps with str keys:
//!
//! - observation: `{"state": f32[dof], "images": {name: u8[...]}, "prompt": str}`;
//! - VLA reply: `{"actions": f32|f64[H, dof], "p": float, ...}`, other fields kept;
//! - robot commands and replies: see `schema/wire.schema.json` and the book (`docs/book/src/zenoh.md`).
//!
//! Invariants: decoding never panics and never allocates more than the input's size; every
//! error names the field (`images.cam_high.dtype`); image bytes are never copied by the decoder
//! (they are slices of the received buffer); the encoder writes exactly what Python's `msgpack`
//! writes for the same message (smallest integer and length forms, float64 for floats), so
//! test vectors made in Python round-trip byte for byte.

mod robot;

use std::collections::BTreeMap;

use bytes::Bytes;
use rmpv::ValueRef;

use crate::exec::{Actions, Image, Observation, Reply};
pub use robot::*;

/// Deepest nesting accepted in a message.
const MAX_DEPTH: usize = 32;

/// A message that cannot be used, and the field at fault.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct WireError {
    /// Dotted path of the field, such as `actions` or `images.cam_high.shape`; `$` for the
    /// message as a whole.
    pub field: String,
    pub message: String,
}

fn err(field: &str, message: impl Into<String>) -> WireError {
    WireError {
        field: field.to_owned(),
        message: message.into(),
    }
}

/// The element types the protocol carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    F4,
    F8,
    U1,
}

impl Dtype {
    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::F4 => "<f4",
            Dtype::F8 => "<f8",
            Dtype::U1 => "|u1",
        }
    }

    fn parse(s: &str) -> Option<Dtype> {
        match s {
            "<f4" => Some(Dtype::F4),
            "<f8" => Some(Dtype::F8),
            "|u1" | "<u1" => Some(Dtype::U1),
            _ => None,
        }
    }

    fn size(self) -> usize {
        match self {
            Dtype::F4 => 4,
            Dtype::F8 => 8,
            Dtype::U1 => 1,
        }
    }
}

/// A decoded ndarray: its bytes are borrowed from the message.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray<'a> {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

impl NdArray<'_> {
    /// The values as `f32`, from `<f4` or `<f8`.
    pub fn to_f32(&self, field: &str) -> Result<Vec<f32>, WireError> {
        let out: Vec<f32> = match self.dtype {
            Dtype::F4 => self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F8 => self
                .data
                .chunks_exact(8)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    f64::from_le_bytes(b) as f32
                })
                .collect(),
            Dtype::U1 => {
                return Err(err(
                    &format!("{field}.dtype"),
                    "expected `<f4` or `<f8`, found `|u1`",
                ));
            }
        };
        if let Some(i) = out.iter().position(|v| !v.is_finite()) {
            return Err(err(
                field,
                format!("element {i} is not finite ({})", out[i]),
            ));
        }
        Ok(out)
    }
}

/// Parses one message; trailing bytes are an error.
pub fn parse(buf: &[u8]) -> Result<ValueRef<'_>, WireError> {
    let mut rd = buf;
    let v = rmpv::decode::read_value_ref_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| err("$", format!("not MessagePack: {e}")))?;
    if !rd.is_empty() {
        return Err(err(
            "$",
            format!("{} bytes after the end of the message", rd.len()),
        ));
    }
    Ok(v)
}

fn type_name(v: &ValueRef<'_>) -> &'static str {
    match v {
        ValueRef::Nil => "nil",
        ValueRef::Boolean(_) => "a boolean",
        ValueRef::Integer(_) => "an integer",
        ValueRef::F32(_) | ValueRef::F64(_) => "a float",
        ValueRef::String(_) => "a str",
        ValueRef::Binary(_) => "a bin",
        ValueRef::Array(_) => "an array",
        ValueRef::Map(_) => "a map",
        ValueRef::Ext(..) => "an ext",
    }
}

/// The entries of a message map with str keys.
pub fn entries<'v, 'a>(
    v: &'v ValueRef<'a>,
    field: &str,
) -> Result<&'v [(ValueRef<'a>, ValueRef<'a>)], WireError> {
    match v {
        ValueRef::Map(m) => Ok(m),
        other => Err(err(
            field,
            format!("expected a map, found {}", type_name(other)),
        )),
    }
}

fn key_str<'v>(k: &'v ValueRef<'_>) -> Option<&'v str> {
    match k {
        ValueRef::String(s) => s.as_str(),
        _ => None,
    }
}

pub fn get<'v, 'a>(map: &'v [(ValueRef<'a>, ValueRef<'a>)], key: &str) -> Option<&'v ValueRef<'a>> {
    map.iter()
        .find(|(k, _)| key_str(k) == Some(key))
        .map(|(_, v)| v)
}

fn marker<'v, 'a>(
    map: &'v [(ValueRef<'a>, ValueRef<'a>)],
    key: &str,
    field: &str,
) -> Result<Option<&'v ValueRef<'a>>, WireError> {
    for (k, v) in map {
        match k {
            ValueRef::Binary(b) if *b == key.as_bytes() => return Ok(Some(v)),
            ValueRef::String(s) if s.as_str() == Some(key) => {
                return Err(err(
                    &format!("{field}.{key}"),
                    "ndarray marker keys must be msgpack bin (as msgpack_numpy writes them), found str",
                ));
            }
            _ => {}
        }
    }
    Ok(None)
}

fn as_usize(v: &ValueRef<'_>) -> Option<usize> {
    match v {
        ValueRef::Integer(i) => i.as_u64().and_then(|u| usize::try_from(u).ok()),
        _ => None,
    }
}

/// Whether a value is an msgpack_numpy ndarray (bin `__ndarray__` key).
fn is_ndarray(v: &ValueRef<'_>) -> bool {
    matches!(v, ValueRef::Map(m) if m.iter().any(|(k, _)| matches!(k, ValueRef::Binary(b) if *b == b"__ndarray__")))
}

/// Decodes an msgpack_numpy ndarray.
pub fn ndarray<'a>(v: &ValueRef<'a>, field: &str) -> Result<NdArray<'a>, WireError> {
    let map = entries(v, field)?;
    if marker(map, "__ndarray__", field)?.is_none() {
        return Err(err(
            field,
            format!(
                "expected an ndarray (a map with bin key `__ndarray__`), found {}",
                type_name(v)
            ),
        ));
    }
    let f = |k: &str| format!("{field}.{k}");
    let dtype = match marker(map, "dtype", field)? {
        Some(ValueRef::String(s)) => {
            let s = s.as_str().ok_or_else(|| err(&f("dtype"), "not UTF-8"))?;
            Dtype::parse(s).ok_or_else(|| {
                err(
                    &f("dtype"),
                    format!("unsupported dtype `{s}` (expected `<f4`, `<f8` or `|u1`)"),
                )
            })?
        }
        Some(other) => {
            return Err(err(
                &f("dtype"),
                format!("expected a str, found {}", type_name(other)),
            ));
        }
        None => return Err(err(&f("dtype"), "missing")),
    };
    let shape = match marker(map, "shape", field)? {
        Some(ValueRef::Array(dims)) => dims
            .iter()
            .map(|d| {
                as_usize(d)
                    .ok_or_else(|| err(&f("shape"), "dimensions must be non-negative integers"))
            })
            .collect::<Result<Vec<usize>, _>>()?,
        Some(other) => {
            return Err(err(
                &f("shape"),
                format!("expected an array of integers, found {}", type_name(other)),
            ));
        }
        None => return Err(err(&f("shape"), "missing")),
    };
    let data: &'a [u8] = match marker(map, "data", field)? {
        Some(ValueRef::Binary(b)) => b,
        Some(other) => {
            return Err(err(
                &f("data"),
                format!("expected a bin, found {}", type_name(other)),
            ));
        }
        None => return Err(err(&f("data"), "missing")),
    };
    let count = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| err(&f("shape"), "too large"))?;
    let expected = count
        .checked_mul(dtype.size())
        .ok_or_else(|| err(&f("shape"), "too large"))?;
    if data.len() != expected {
        return Err(err(
            &f("data"),
            format!(
                "{} bytes do not fill shape {shape:?} of {} ({expected} bytes)",
                data.len(),
                dtype.as_str()
            ),
        ));
    }
    Ok(NdArray { dtype, shape, data })
}

/// A probability: a float, 0 or 1, a numpy scalar, or a one-element float ndarray.
fn probability(v: &ValueRef<'_>, field: &str) -> Result<f64, WireError> {
    let p = any_number(v, field)?;
    if !p.is_finite() || !(0.0..=1.0).contains(&p) {
        return Err(err(field, format!("must be a number in [0, 1], found {p}")));
    }
    Ok(p)
}

/// A finite number.
fn number(v: &ValueRef<'_>, field: &str) -> Result<f64, WireError> {
    let p = any_number(v, field)?;
    if !p.is_finite() {
        return Err(err(field, format!("must be a finite number, found {p}")));
    }
    Ok(p)
}

/// A number: a float, an integer, a one-element ndarray or a numpy scalar.
fn any_number(v: &ValueRef<'_>, field: &str) -> Result<f64, WireError> {
    let p = match v {
        ValueRef::F64(x) => *x,
        ValueRef::F32(x) => f64::from(*x),
        ValueRef::Integer(i) => i.as_f64().ok_or_else(|| err(field, "not a number"))?,
        ValueRef::Map(_) if is_ndarray(v) => {
            let a = ndarray(v, field)?;
            if a.shape.iter().product::<usize>() != 1 {
                return Err(err(
                    field,
                    format!("expected one value, found shape {:?}", a.shape),
                ));
            }
            match a.dtype {
                Dtype::F8 => f64::from_le_bytes(a.data[..8].try_into().expect("8 bytes")),
                Dtype::F4 => {
                    f64::from(f32::from_le_bytes(a.data[..4].try_into().expect("4 bytes")))
                }
                Dtype::U1 => {
                    return Err(err(
                        &format!("{field}.dtype"),
                        "expected `<f4` or `<f8`, found `|u1`",
                    ));
                }
            }
        }
        ValueRef::Map(m) => {
            if marker(m, "__npgeneric__", field)?.is_none() {
                return Err(err(field, "expected a number, found a map"));
            }
            match marker(m, "data", field)? {
                Some(inner) => any_number(inner, &format!("{field}.data"))?,
                None => return Err(err(&format!("{field}.data"), "missing")),
            }
        }
        other => {
            return Err(err(
                field,
                format!("expected a number, found {}", type_name(other)),
            ));
        }
    };
    Ok(p)
}

/// `outputs: {NAME: number, ...}`: named outputs beside `p`.
fn outputs(v: &ValueRef<'_>) -> Result<BTreeMap<String, f64>, WireError> {
    let mut out = BTreeMap::new();
    for (k, v) in entries(v, "outputs")? {
        let name = key_str(k).ok_or_else(|| err("outputs", "output names must be str"))?;
        out.insert(name.to_owned(), number(v, &format!("outputs.{name}"))?);
    }
    Ok(out)
}

/// A msgpack value as JSON, for the trace. Arrays of numbers stay arrays; ndarrays become
/// `{"dtype", "shape"}` summaries and bins their length, so a trace never holds raw buffers.
pub fn to_json(v: &ValueRef<'_>) -> serde_json::Value {
    use serde_json::Value as J;
    match v {
        ValueRef::Nil => J::Null,
        ValueRef::Boolean(b) => J::Bool(*b),
        ValueRef::Integer(i) => i
            .as_i64()
            .map(J::from)
            .or_else(|| i.as_u64().map(J::from))
            .unwrap_or(J::Null),
        ValueRef::F32(x) => serde_json::Number::from_f64(f64::from(*x)).map_or(J::Null, J::Number),
        ValueRef::F64(x) => serde_json::Number::from_f64(*x).map_or(J::Null, J::Number),
        ValueRef::String(s) => J::String(s.as_str().unwrap_or("<invalid UTF-8>").to_owned()),
        ValueRef::Binary(b) => serde_json::json!({ "bin_bytes": b.len() }),
        ValueRef::Array(items) => J::Array(items.iter().map(to_json).collect()),
        ValueRef::Map(_) if is_ndarray(v) => match ndarray(v, "") {
            Ok(a) => serde_json::json!({ "dtype": a.dtype.as_str(), "shape": a.shape }),
            Err(e) => serde_json::json!({ "invalid_ndarray": e.message }),
        },
        ValueRef::Map(m) => J::Object(
            m.iter()
                .map(|(k, v)| {
                    let key = match k {
                        ValueRef::String(s) => s.as_str().unwrap_or("?").to_owned(),
                        ValueRef::Binary(b) => String::from_utf8_lossy(b).into_owned(),
                        other => to_json(other).to_string(),
                    };
                    (key, to_json(v))
                })
                .collect(),
        ),
        ValueRef::Ext(t, d) => serde_json::json!({ "ext": t, "bytes": d.len() }),
    }
}

/// JSON as msgpack (str keys, float64 for non-integers), for events sent over the wire.
pub fn write_json(buf: &mut Vec<u8>, v: &serde_json::Value) {
    use serde_json::Value as J;
    match v {
        J::Null => buf.push(0xc0),
        J::Bool(b) => buf.push(if *b { 0xc3 } else { 0xc2 }),
        J::Number(n) => {
            if let Some(u) = n.as_u64() {
                let _ = rmp::encode::write_uint(buf, u);
            } else if let Some(i) = n.as_i64() {
                let _ = rmp::encode::write_sint(buf, i);
            } else {
                let _ = rmp::encode::write_f64(buf, n.as_f64().unwrap_or(f64::NAN));
            }
        }
        J::String(s) => write_str(buf, s),
        J::Array(items) => {
            let _ = rmp::encode::write_array_len(buf, items.len() as u32);
            for i in items {
                write_json(buf, i);
            }
        }
        J::Object(m) => {
            let _ = rmp::encode::write_map_len(buf, m.len() as u32);
            for (k, v) in m {
                write_str(buf, k);
                write_json(buf, v);
            }
        }
    }
}

// Writing into a Vec cannot fail; rmp's Result is for generic writers.

pub fn write_str(buf: &mut Vec<u8>, s: &str) {
    let _ = rmp::encode::write_str(buf, s);
}

pub fn write_map_len(buf: &mut Vec<u8>, n: usize) {
    let _ = rmp::encode::write_map_len(buf, n as u32);
}

pub fn write_array_len(buf: &mut Vec<u8>, n: usize) {
    let _ = rmp::encode::write_array_len(buf, n as u32);
}

pub fn write_f64(buf: &mut Vec<u8>, x: f64) {
    let _ = rmp::encode::write_f64(buf, x);
}

pub fn write_bool(buf: &mut Vec<u8>, b: bool) {
    let _ = rmp::encode::write_bool(buf, b);
}

/// Writes an ndarray exactly as `msgpack_numpy.pack_array` does.
pub fn write_ndarray(buf: &mut Vec<u8>, dtype: Dtype, shape: &[usize], data: &[u8]) {
    write_ndarray_with(buf, dtype, shape, data.len(), |buf| {
        buf.extend_from_slice(data)
    });
}

/// An ndarray whose `len` data bytes `data` writes (or shares) after their length.
fn write_ndarray_with(
    buf: &mut Vec<u8>,
    dtype: Dtype,
    shape: &[usize],
    len: usize,
    data: impl FnOnce(&mut Vec<u8>),
) {
    write_map_len(buf, 4);
    let _ = rmp::encode::write_bin(buf, b"__ndarray__");
    write_bool(buf, true);
    let _ = rmp::encode::write_bin(buf, b"data");
    let _ = rmp::encode::write_bin_len(buf, len as u32);
    data(buf);
    let _ = rmp::encode::write_bin(buf, b"dtype");
    write_str(buf, dtype.as_str());
    let _ = rmp::encode::write_bin(buf, b"shape");
    let _ = rmp::encode::write_array_len(buf, shape.len() as u32);
    for &d in shape {
        let _ = rmp::encode::write_uint(buf, d as u64);
    }
}

pub fn write_f32_array(buf: &mut Vec<u8>, shape: &[usize], values: &[f32]) {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    write_ndarray(buf, Dtype::F4, shape, &data);
}

/// Re-encodes a parsed message (the generic round trip of the test vectors).
pub fn write_value(buf: &mut Vec<u8>, v: &ValueRef<'_>) {
    let _ = rmpv::encode::write_value_ref(buf, v);
}

/// Encodes an observation: `{"state", "images", "prompt"}` (prompt omitted when `None`, as
/// in the robot's observe reply).
pub fn encode_observation(obs: &Observation, prompt: Option<&str>) -> Vec<u8> {
    encode_request(obs, prompt, None)
}

/// [`encode_observation`] with a `request_id` entry, which a server echoes in its reply so
/// that the client can tell a reply to another request (openpi's protocol has no id of its
/// own; an unmodified server ignores the entry and echoes nothing).
pub fn encode_request(
    obs: &Observation,
    prompt: Option<&str>,
    request_id: Option<&str>,
) -> Vec<u8> {
    let image_bytes: usize = obs.images.iter().map(|i| i.data.len() + 64).sum();
    let mut buf = Vec::with_capacity(image_bytes + 256);
    write_observation(obs, prompt, request_id, &mut buf, &mut |buf, data| {
        buf.extend_from_slice(data)
    });
    buf
}

/// The key of the request id in an observation and in the reply that echoes it.
pub const REQUEST_ID_KEY: &str = "request_id";

/// A piece of an encoded message: bytes written for it, or a buffer it shares.
#[derive(Debug, Clone, PartialEq)]
pub enum Piece {
    Written(Vec<u8>),
    Shared(Bytes),
}

/// Images at least this large are shared rather than copied by [`observation_pieces`]: below
/// it, a copy costs less than one more buffer to send.
pub const SHARE_FROM: usize = 16 * 1024;

/// The bytes of [`encode_observation`], in pieces: the camera images of at least
/// [`SHARE_FROM`] bytes are the observation's own buffers, not copies, for a transport that
/// sends several buffers as one message (zenoh's `ZBytes`).
pub fn observation_pieces(obs: &Observation, prompt: Option<&str>) -> Vec<Piece> {
    let mut pieces = Vec::with_capacity(2 * obs.images.len() + 1);
    let mut buf = Vec::with_capacity(256);
    let shared = |buf: &mut Vec<u8>, data: &Bytes| {
        if data.len() < SHARE_FROM {
            buf.extend_from_slice(data);
        } else {
            pieces.push(Piece::Written(std::mem::take(buf)));
            pieces.push(Piece::Shared(data.clone()));
        }
    };
    let mut shared = shared;
    write_observation(obs, prompt, None, &mut buf, &mut shared);
    if !buf.is_empty() {
        pieces.push(Piece::Written(buf));
    }
    pieces
}

/// The one encoder of observations: `image` writes each image's data after its length.
fn write_observation(
    obs: &Observation,
    prompt: Option<&str>,
    request_id: Option<&str>,
    buf: &mut Vec<u8>,
    image: &mut dyn FnMut(&mut Vec<u8>, &Bytes),
) {
    write_map_len(
        buf,
        2 + usize::from(prompt.is_some()) + usize::from(request_id.is_some()),
    );
    write_state_images(obs, buf, image);
    if let Some(p) = prompt {
        write_str(buf, "prompt");
        write_str(buf, p);
    }
    if let Some(id) = request_id {
        write_str(buf, REQUEST_ID_KEY);
        write_str(buf, id);
    }
}

/// An observation's `state` and `images` entries.
fn write_state_images(
    obs: &Observation,
    buf: &mut Vec<u8>,
    image: &mut dyn FnMut(&mut Vec<u8>, &Bytes),
) {
    write_str(buf, "state");
    write_f32_array(buf, &[obs.state.len()], &obs.state);
    write_str(buf, "images");
    write_map_len(buf, obs.images.len());
    for img in &obs.images {
        write_str(buf, &img.name);
        write_ndarray_with(buf, Dtype::U1, &img.shape, img.data.len(), |buf| {
            image(buf, &img.data)
        });
    }
}

/// Decodes an observation; image bytes are slices of `payload`, not copies.
pub fn decode_observation(payload: &Bytes) -> Result<(Observation, Option<String>), WireError> {
    let v = parse(payload)?;
    let map = entries(&v, "$")?;
    let obs = observation_of(map, payload, "")?;
    let prompt = match get(map, "prompt") {
        None => None,
        Some(ValueRef::String(s)) => Some(
            s.as_str()
                .ok_or_else(|| err("prompt", "not UTF-8"))?
                .to_owned(),
        ),
        Some(other) => {
            return Err(err(
                "prompt",
                format!("expected a str, found {}", type_name(other)),
            ));
        }
    };
    Ok((obs, prompt))
}

/// The `state` and `images` of an observation's map (fields named under `at`, such as
/// `frames[3].`); image bytes are slices of `payload`.
fn observation_of(
    map: &[(ValueRef<'_>, ValueRef<'_>)],
    payload: &Bytes,
    at: &str,
) -> Result<Observation, WireError> {
    let state = get(map, "state").ok_or_else(|| err(&format!("{at}state"), "missing"))?;
    let state_arr = ndarray(state, &format!("{at}state"))?;
    if state_arr.shape.len() != 1 {
        return Err(err(
            &format!("{at}state.shape"),
            format!("expected one dimension, found {:?}", state_arr.shape),
        ));
    }
    let state = state_arr.to_f32(&format!("{at}state"))?;
    let images_v = get(map, "images").ok_or_else(|| err(&format!("{at}images"), "missing"))?;
    let mut images = Vec::new();
    for (k, v) in entries(images_v, &format!("{at}images"))? {
        let name =
            key_str(k).ok_or_else(|| err(&format!("{at}images"), "image names must be str"))?;
        let field = format!("{at}images.{name}");
        let a = ndarray(v, &field)?;
        if a.dtype != Dtype::U1 {
            return Err(err(
                &format!("{field}.dtype"),
                format!("expected `|u1`, found `{}`", a.dtype.as_str()),
            ));
        }
        if a.shape.len() != 3 {
            return Err(err(
                &format!("{field}.shape"),
                format!("expected 3 dimensions (CHW or HWC), found {:?}", a.shape),
            ));
        }
        images.push(Image {
            name: name.to_owned(),
            shape: a.shape,
            data: payload.slice_ref(a.data),
        });
    }
    Ok(Observation { state, images })
}

/// Key in replies whose value is a list of trace events the peer adds to the engine's trace
/// (the simulator's ground truth when it runs as a separate process).
pub const EVENTS_KEY: &str = "seqrun_events";

/// Decodes a VLA reply for a robot with `dof` action dimensions.
pub fn decode_reply(
    payload: &[u8],
    dof: usize,
) -> Result<(Reply, Vec<serde_json::Value>), WireError> {
    let v = parse(payload)?;
    let map = entries(&v, "$")?;
    let actions_v = get(map, "actions").ok_or_else(|| err("actions", "missing"))?;
    let a = ndarray(actions_v, "actions")?;
    if a.shape.len() != 2 || a.shape[1] != dof || a.shape[0] == 0 {
        return Err(err(
            "actions.shape",
            format!("expected [H, {dof}] with H ≥ 1, found {:?}", a.shape),
        ));
    }
    let data = a.to_f32("actions")?;
    let features = match get(map, "features") {
        None => None,
        Some(v) => {
            let a = ndarray(v, "features")?;
            if a.shape.iter().filter(|&&d| d != 1).count() > 1 {
                return Err(err(
                    "features.shape",
                    format!("expected one dimension, found {:?}", a.shape),
                ));
            }
            Some(a.to_f32("features")?)
        }
    };
    // Without `p`, the stage's signal in the engine gives it (a completion head over the
    // features, a detector over the observation); a stage without one refuses the reply then,
    // naming `p` as missing.
    let p = match get(map, "p") {
        Some(p_v) => Some(probability(p_v, "p")?),
        None => None,
    };
    let outputs = match get(map, "outputs") {
        None => BTreeMap::new(),
        Some(v) => outputs(v)?,
    };
    let mut extra = serde_json::Map::new();
    let mut events = Vec::new();
    for (k, v) in map {
        let Some(key) = key_str(k) else { continue };
        match key {
            "actions" | "p" | "features" | "outputs" => {}
            EVENTS_KEY => events = events_of(v),
            _ => {
                extra.insert(key.to_owned(), to_json(v));
            }
        }
    }
    Ok((
        Reply {
            actions: Actions {
                horizon: a.shape[0],
                dof,
                data,
            },
            p,
            features,
            outputs,
            extra,
        },
        events,
    ))
}

fn events_of(v: &ValueRef<'_>) -> Vec<serde_json::Value> {
    match to_json(v) {
        serde_json::Value::Array(items) => items,
        _ => Vec::new(),
    }
}

/// Encodes a VLA reply as a Python server would: `actions` (f32), `p`, then the extra fields.
pub fn encode_reply(reply: &Reply, events: &[serde_json::Value]) -> Vec<u8> {
    let mut buf = Vec::with_capacity(reply.actions.data.len() * 4 + 128);
    let n = 1
        + usize::from(reply.p.is_some())
        + usize::from(reply.features.is_some())
        + usize::from(!reply.outputs.is_empty())
        + reply.extra.len()
        + usize::from(!events.is_empty());
    write_map_len(&mut buf, n);
    write_str(&mut buf, "actions");
    write_f32_array(
        &mut buf,
        &[reply.actions.horizon, reply.actions.dof],
        &reply.actions.data,
    );
    if let Some(p) = reply.p {
        write_str(&mut buf, "p");
        write_f64(&mut buf, p);
    }
    if let Some(f) = &reply.features {
        write_str(&mut buf, "features");
        write_f32_array(&mut buf, &[f.len()], f);
    }
    if !reply.outputs.is_empty() {
        write_str(&mut buf, "outputs");
        write_map_len(&mut buf, reply.outputs.len());
        for (k, v) in &reply.outputs {
            write_str(&mut buf, k);
            write_f64(&mut buf, *v);
        }
    }
    for (k, v) in &reply.extra {
        write_str(&mut buf, k);
        write_json(&mut buf, v);
    }
    if !events.is_empty() {
        write_str(&mut buf, EVENTS_KEY);
        write_json(&mut buf, &serde_json::Value::Array(events.to_vec()));
    }
    buf
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs() -> Observation {
        Observation {
            state: (0..14).map(|i| i as f32 * 0.5).collect(),
            images: vec![Image {
                name: "cam_high".into(),
                shape: vec![3, 2, 2],
                data: Bytes::from((0u8..12).collect::<Vec<_>>()),
            }],
        }
    }

    #[test]
    fn recorded_chunks_ask_for_frames_and_the_answer_carries_one_per_row() {
        let one = [("kinder#1".to_owned(), "Pick up the kinder".to_owned())];
        let rec = |rows| crate::exec::Recording { stages: &one, rows };
        let frames_of = |b: Vec<u8>| match decode_execute(&b).unwrap() {
            Command::Execute { frames, .. } => frames,
            other => panic!("{other:?}"),
        };
        let every = encode_execute_recorded(&[0.5; 28], 14, rec(&[0, 1]));
        assert_eq!(frames_of(every), Some(vec![0, 1]));
        let some = encode_execute_recorded(&[0.5; 42], 14, rec(&[1]));
        assert_eq!(frames_of(some), Some(vec![1]));
        assert_eq!(frames_of(encode_execute(&[0.5; 14], 14)), None);
        let frames = vec![
            crate::exec::Frame {
                obs: obs(),
                labels: vec![Some(true)],
            },
            crate::exec::Frame {
                obs: obs(),
                labels: vec![None],
            },
        ];
        let names = ["kinder#1".to_owned()];
        let event = serde_json::json!({"event": "truth", "what": "reached 2"});
        let bytes = Bytes::from(encode_frames(std::slice::from_ref(&event), &frames, &names));
        let (back, events) = decode_frames(&bytes, 2, &one).unwrap();
        assert_eq!(back, frames);
        assert_eq!(events, [event]);
        // An acknowledgement is not enough, and the count must match the rows.
        let field = |b: Vec<u8>, rows| {
            decode_frames(&Bytes::from(b), rows, &one)
                .unwrap_err()
                .field
        };
        assert_eq!(field(encode_ack(&[]), 2), "frames");
        let e = decode_frames(&bytes, 3, &one).unwrap_err();
        assert_eq!(e.message, "2 frames where 3 were asked for");
        let mut bad = obs();
        bad.state.clear();
        let b = encode_frames(
            &[],
            &[crate::exec::Frame {
                obs: Observation {
                    images: vec![],
                    ..bad
                },
                labels: vec![None],
            }],
            &names,
        );
        assert!(decode_frames(&Bytes::from(b), 1, &one).is_ok());
    }

    #[test]
    fn a_chunk_recorded_for_several_stages_names_them_and_its_frames_label_each() {
        let two = [
            ("gummies".to_owned(), "Pick up the gummies".to_owned()),
            ("snickers#1".to_owned(), "Pick up the snickers".to_owned()),
        ];
        let names: Vec<String> = two.iter().map(|(s, _)| s.clone()).collect();
        let rec = crate::exec::Recording {
            stages: &two,
            rows: &[0],
        };
        let b = encode_execute_recorded(&[0.5; 28], 14, rec);
        let Command::Execute { frames, stages, .. } = decode_execute(&b).unwrap() else {
            panic!("not an execute")
        };
        assert_eq!((frames, &stages), (Some(vec![0]), &names));
        // Old drivers read the first stage where they always did.
        let v = parse(&b).unwrap();
        let map = entries(&v, "$").unwrap();
        assert!(
            matches!(get(map, "stage"), Some(ValueRef::String(s)) if s.as_str() == Some("gummies"))
        );
        // Each stage's label, by stage; one the driver could not label stays unknown.
        let frames = vec![
            crate::exec::Frame {
                obs: obs(),
                labels: vec![Some(false), Some(true)],
            },
            crate::exec::Frame {
                obs: obs(),
                labels: vec![None, Some(true)],
            },
        ];
        let bytes = Bytes::from(encode_frames(&[], &frames, &names));
        let (back, _) = decode_frames(&bytes, 2, &two).unwrap();
        assert_eq!(back, frames);
        // A label for a stage the chunk did not record is refused, naming the frame and stage.
        let other = [two[0].clone(), ("lollipop".to_owned(), "x".to_owned())];
        let e = decode_frames(&bytes, 2, &other).unwrap_err();
        assert_eq!(e.field, "frames[0].in_progress.\"snickers#1\"");
        // An execute that named no stage still gets the robot's one label back.
        let bare = Bytes::from(encode_frames(&[], &frames[..1], &[]));
        let (back, _) = decode_frames(&bare, 1, &two[..1]).unwrap();
        assert_eq!(back[0].labels, vec![Some(false)]);
        // A bare boolean labels the first stage, as a driver that reads only `stage` sends it.
        let single = Bytes::from(encode_frames(&[], &frames[..1], &names[..1]));
        let (back, _) = decode_frames(&single, 1, &two).unwrap();
        assert_eq!(back[0].labels, vec![Some(false), None]);
    }

    #[test]
    fn observations_round_trip_without_copying_images() {
        let bytes = Bytes::from(encode_observation(&obs(), Some("Pick up the kinder")));
        let (back, prompt) = decode_observation(&bytes).unwrap();
        assert_eq!(back, obs());
        assert_eq!(prompt.as_deref(), Some("Pick up the kinder"));
        // The image is a view into the received buffer.
        let img = &back.images[0].data;
        let start = img.as_ptr() as usize - bytes.as_ptr() as usize;
        assert!(start < bytes.len());
    }

    #[test]
    fn replies_round_trip_and_keep_unknown_fields() {
        let mut extra = serde_json::Map::new();
        extra.insert(
            "policy_timing".into(),
            serde_json::json!({"infer_ms": 12.5}),
        );
        let r = Reply {
            actions: Actions {
                horizon: 2,
                dof: 3,
                data: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0],
            },
            p: Some(0.25),
            features: None,
            outputs: Default::default(),
            extra,
        };
        let (back, events) = decode_reply(&encode_reply(&r, &[]), 3).unwrap();
        assert_eq!(back, r);
        assert!(events.is_empty());
    }

    #[test]
    fn errors_name_the_field() {
        let field = |bytes: &[u8], dof| decode_reply(bytes, dof).unwrap_err().field;
        let r = Reply {
            actions: Actions {
                horizon: 1,
                dof: 2,
                data: vec![0.0, f32::NAN],
            },
            p: Some(0.5),
            features: None,
            outputs: Default::default(),
            extra: Default::default(),
        };
        assert_eq!(field(&encode_reply(&r, &[]), 2), "actions");
        let mut ok = r.clone();
        ok.actions.data[1] = 1.0;
        assert_eq!(field(&encode_reply(&ok, &[]), 3), "actions.shape");
        ok.p = Some(1.5);
        assert_eq!(field(&encode_reply(&ok, &[]), 2), "p");
        assert_eq!(field(b"\xc1 garbage", 2), "$");
        assert_eq!(field(&[0x80], 2), "actions");
    }
}
