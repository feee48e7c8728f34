//! The robot's messages: `execute` (with the frames a recording asks for), `home` (whole or
//! per arm), their acks, and errors.

use super::*;

/// Robot commands: `{"actions": f32[N, dof]}`, `{"pose": f32[dof]}`, `{}`.
pub fn encode_execute(actions: &[f32], dof: usize) -> Vec<u8> {
    let mut buf = Vec::with_capacity(actions.len() * 4 + 64);
    write_map_len(&mut buf, 1);
    write_str(&mut buf, "actions");
    write_f32_array(&mut buf, &[actions.len() / dof.max(1), dof], actions);
    buf
}

/// A recorded chunk: `{"actions": f32[N, dof], "frames": true, "stage": str, "prompt": str,
/// "frame_rows": [int]}`. The driver answers with a frame per row of `frame_rows` (each taken
/// just before that row; without the field, every row) ([`decode_frames`]); `stage` and
/// `prompt` let it label the frames from its own ground truth. In a parallel region, where
/// several stages run at once, `stage` and `prompt` name the first and `stages` lists them all
/// (`[{"stage": str, "prompt": str}, ...]`), and a frame's `in_progress` is a map from stage to
/// label. Optional fields: a driver that records nothing never sees them.
pub fn encode_execute_recorded(
    actions: &[f32],
    dof: usize,
    recording: crate::exec::Recording<'_>,
) -> Vec<u8> {
    let n = actions.len() / dof.max(1);
    let every_row =
        recording.rows.len() == n && recording.rows.iter().enumerate().all(|(i, &r)| i == r);
    let several = recording.stages.len() > 1;
    let (stage, prompt) = recording
        .stages
        .first()
        .map_or(("", ""), |(s, p)| (s.as_str(), p.as_str()));
    let mut buf = Vec::with_capacity(actions.len() * 4 + 128);
    write_map_len(&mut buf, 4 + usize::from(!every_row) + usize::from(several));
    write_str(&mut buf, "actions");
    write_f32_array(&mut buf, &[actions.len() / dof.max(1), dof], actions);
    write_str(&mut buf, "frames");
    write_bool(&mut buf, true);
    write_str(&mut buf, "stage");
    write_str(&mut buf, stage);
    write_str(&mut buf, "prompt");
    write_str(&mut buf, prompt);
    if several {
        write_str(&mut buf, "stages");
        write_json(
            &mut buf,
            &serde_json::Value::Array(
                recording
                    .stages
                    .iter()
                    .map(|(s, p)| serde_json::json!({"stage": s, "prompt": p}))
                    .collect(),
            ),
        );
    }
    if !every_row {
        write_str(&mut buf, "frame_rows");
        write_json(
            &mut buf,
            &serde_json::Value::Array(recording.rows.iter().map(|&r| r.into()).collect()),
        );
    }
    buf
}

pub fn encode_home(pose: &[f32]) -> Vec<u8> {
    let mut buf = Vec::with_capacity(pose.len() * 4 + 64);
    write_map_len(&mut buf, 1);
    write_str(&mut buf, "pose");
    write_f32_array(&mut buf, &[pose.len()], pose);
    buf
}

/// Per-arm homing: `{"pose": f32[dof], "dims": [int, ...]}`. Only `dims` go home; the pose
/// holds every other dimension where it was commanded last, so a driver that does not know
/// `dims` (an optional field: wire-compatible) homes the whole pose and still leaves the other
/// arm where it is.
pub fn encode_home_dims(pose: &[f32], dims: &[usize]) -> Vec<u8> {
    let mut buf = Vec::with_capacity(pose.len() * 4 + dims.len() * 2 + 64);
    write_map_len(&mut buf, 2);
    write_str(&mut buf, "pose");
    write_f32_array(&mut buf, &[pose.len()], pose);
    write_str(&mut buf, "dims");
    write_json(
        &mut buf,
        &serde_json::Value::Array(dims.iter().map(|&d| d.into()).collect()),
    );
    buf
}

pub fn encode_empty() -> Vec<u8> {
    vec![0x80]
}

/// A robot command as the driver receives it.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    Execute {
        actions: Vec<f32>,
        dof: usize,
        /// `frames: true`: answer with a frame before each of these rows (every row unless
        /// `frame_rows` names some).
        frames: Option<Vec<usize>>,
        /// With `frames`: the stages recorded (`stages`, else `stage`), whose labels the
        /// frames carry.
        stages: Vec<String>,
    },
    /// `dims`: only these dimensions go home (per-arm homing); `None`: the whole pose.
    Home {
        pose: Vec<f32>,
        dims: Option<Vec<usize>>,
    },
}

pub fn decode_execute(payload: &[u8]) -> Result<Command, WireError> {
    let v = parse(payload)?;
    let map = entries(&v, "$")?;
    let a = ndarray(
        get(map, "actions").ok_or_else(|| err("actions", "missing"))?,
        "actions",
    )?;
    if a.shape.len() != 2 {
        return Err(err(
            "actions.shape",
            format!("expected [N, dof], found {:?}", a.shape),
        ));
    }
    let wanted = match get(map, "frames") {
        None | Some(ValueRef::Nil) => false,
        Some(ValueRef::Boolean(b)) => *b,
        Some(other) => {
            return Err(err(
                "frames",
                format!("expected a boolean, found {}", type_name(other)),
            ));
        }
    };
    let rows = a.shape[0];
    let frames = match (wanted, get(map, "frame_rows")) {
        (false, _) => None,
        (true, None | Some(ValueRef::Nil)) => Some((0..rows).collect()),
        (true, Some(ValueRef::Array(items))) => {
            let mut out = Vec::with_capacity(items.len());
            for (i, item) in items.iter().enumerate() {
                match item {
                    ValueRef::Integer(n) if n.as_u64().is_some_and(|r| (r as usize) < rows) => {
                        out.push(n.as_u64().unwrap_or_default() as usize)
                    }
                    other => {
                        return Err(err(
                            "frame_rows",
                            format!(
                                "frame_rows[{i}] must be a row of the chunk (0 to {}), found {}",
                                rows.saturating_sub(1),
                                to_json(other)
                            ),
                        ));
                    }
                }
            }
            Some(out)
        }
        (true, Some(other)) => {
            return Err(err(
                "frame_rows",
                format!("expected a list of rows, found {}", type_name(other)),
            ));
        }
    };
    let stages = match (&frames, get(map, "stages")) {
        (None, _) => Vec::new(),
        (Some(_), None | Some(ValueRef::Nil)) => match get(map, "stage") {
            Some(ValueRef::String(s)) => vec![s.as_str().unwrap_or_default().to_owned()],
            _ => Vec::new(),
        },
        (Some(_), Some(ValueRef::Array(items))) => {
            let mut out = Vec::with_capacity(items.len());
            for (i, item) in items.iter().enumerate() {
                let name = match item {
                    ValueRef::Map(m) => match get(m, "stage") {
                        Some(ValueRef::String(s)) => s.as_str().map(str::to_owned),
                        _ => None,
                    },
                    _ => None,
                };
                match name {
                    Some(n) => out.push(n),
                    None => {
                        return Err(err(
                            &format!("stages[{i}].stage"),
                            format!("expected a stage id, found {}", to_json(item)),
                        ));
                    }
                }
            }
            out
        }
        (Some(_), Some(other)) => {
            return Err(err(
                "stages",
                format!("expected a list of stages, found {}", type_name(other)),
            ));
        }
    };
    Ok(Command::Execute {
        actions: a.to_f32("actions")?,
        dof: a.shape[1],
        frames,
        stages,
    })
}

pub fn decode_home(payload: &[u8]) -> Result<Command, WireError> {
    let v = parse(payload)?;
    let map = entries(&v, "$")?;
    let a = ndarray(
        get(map, "pose").ok_or_else(|| err("pose", "missing"))?,
        "pose",
    )?;
    let pose = a.to_f32("pose")?;
    let dims = match get(map, "dims") {
        None | Some(ValueRef::Nil) => None,
        Some(ValueRef::Array(items)) => {
            let mut dims = Vec::with_capacity(items.len());
            for (i, item) in items.iter().enumerate() {
                let d = match item {
                    ValueRef::Integer(n) => n.as_u64().map(|n| n as usize),
                    _ => None,
                };
                match d {
                    Some(d) if d < pose.len() => dims.push(d),
                    _ => {
                        return Err(err(
                            "dims",
                            format!(
                                "dims[{i}] must be a dimension of the pose (0 to {}), found {}",
                                pose.len().saturating_sub(1),
                                to_json(item)
                            ),
                        ));
                    }
                }
            }
            Some(dims)
        }
        Some(other) => {
            return Err(err(
                "dims",
                format!("expected a list of dimensions, found {}", to_json(other)),
            ));
        }
    };
    Ok(Command::Home { pose, dims })
}

/// A robot driver's acknowledgement: `{"ok": true}` plus optional events.
pub fn encode_ack(events: &[serde_json::Value]) -> Vec<u8> {
    let mut buf = Vec::new();
    write_map_len(&mut buf, if events.is_empty() { 1 } else { 2 });
    write_str(&mut buf, "ok");
    write_bool(&mut buf, true);
    if !events.is_empty() {
        write_str(&mut buf, EVENTS_KEY);
        write_json(&mut buf, &serde_json::Value::Array(events.to_vec()));
    }
    buf
}

/// Checks an acknowledgement; returns the events it carries.
pub fn decode_ack(payload: &[u8]) -> Result<Vec<serde_json::Value>, WireError> {
    let v = parse(payload)?;
    ack_events(entries(&v, "$")?)
}

/// The events of an acknowledgement's map, once its `ok` is checked.
pub(super) fn ack_events(
    map: &[(ValueRef<'_>, ValueRef<'_>)],
) -> Result<Vec<serde_json::Value>, WireError> {
    match get(map, "ok") {
        Some(ValueRef::Boolean(true)) => {}
        Some(other) => {
            return Err(err(
                "ok",
                format!("expected true, found {}", to_json(other)),
            ));
        }
        None => return Err(err("ok", "missing")),
    }
    Ok(get(map, EVENTS_KEY).map(events_of).unwrap_or_default())
}

/// A driver's answer to a recorded chunk: `{"ok": true, "frames": [{"state": f32[dof],
/// "images": {...}, "in_progress": bool}, ...]}` (`in_progress` optional: the driver's own
/// ground truth; with several `stages`, a map from each stage it can label to its label),
/// plus optional events. `stages`: the stages the chunk recorded, as [`decode_execute`] read
/// them.
pub fn encode_frames(
    events: &[serde_json::Value],
    frames: &[crate::exec::Frame],
    stages: &[String],
) -> Vec<u8> {
    let mut buf = Vec::new();
    write_map_len(&mut buf, if events.is_empty() { 2 } else { 3 });
    write_str(&mut buf, "ok");
    write_bool(&mut buf, true);
    write_str(&mut buf, "frames");
    write_array_len(&mut buf, frames.len());
    for f in frames {
        // Several stages: a label by stage; one (or an execute that named none): the bare label.
        let by_stage: Vec<(&String, bool)> = stages
            .iter()
            .zip(&f.labels)
            .filter_map(|(s, l)| l.map(|l| (s, l)))
            .collect();
        let single = f
            .labels
            .first()
            .copied()
            .flatten()
            .filter(|_| stages.len() <= 1);
        let labelled = if stages.len() > 1 {
            !by_stage.is_empty()
        } else {
            single.is_some()
        };
        write_map_len(&mut buf, if labelled { 3 } else { 2 });
        write_state_images(&f.obs, &mut buf, &mut |buf, data| {
            buf.extend_from_slice(data)
        });
        if let Some(l) = single {
            write_str(&mut buf, "in_progress");
            write_bool(&mut buf, l);
        } else if labelled {
            write_str(&mut buf, "in_progress");
            write_map_len(&mut buf, by_stage.len());
            for (s, l) in by_stage {
                write_str(&mut buf, s);
                write_bool(&mut buf, l);
            }
        }
    }
    if !events.is_empty() {
        write_str(&mut buf, EVENTS_KEY);
        write_json(&mut buf, &serde_json::Value::Array(events.to_vec()));
    }
    buf
}

/// Checks a driver's answer to a recorded chunk that asked for `rows` frames: an
/// acknowledgement with that many. Returns the frames (image bytes are slices of `payload`) and the events.
pub fn decode_frames(
    payload: &Bytes,
    rows: usize,
    stages: &[(String, String)],
) -> Result<(Vec<crate::exec::Frame>, Vec<serde_json::Value>), WireError> {
    let v = parse(payload)?;
    let map = entries(&v, "$")?;
    let events = ack_events(map)?;
    let Some(list) = get(map, "frames") else {
        return Err(err(
            "frames",
            "missing: recording asks the driver for a frame per executed row (`frames: true` in \
             `execute`), and this driver sent none",
        ));
    };
    let ValueRef::Array(items) = list else {
        return Err(err(
            "frames",
            format!("expected a list, found {}", type_name(list)),
        ));
    };
    if items.len() != rows {
        return Err(err(
            "frames",
            format!("{} frames where {rows} were asked for", items.len()),
        ));
    }
    let mut frames = Vec::with_capacity(rows);
    for (i, item) in items.iter().enumerate() {
        let at = format!("frames[{i}].");
        let m = entries(item, &format!("frames[{i}]"))?;
        let obs = observation_of(m, payload, &at)?;
        let mut labels = vec![None; stages.len()];
        match get(m, "in_progress") {
            None | Some(ValueRef::Nil) => {}
            // One stage recorded: its label. (With several, a driver that knows only the
            // first stage's field may still answer so.)
            Some(ValueRef::Boolean(b)) => {
                if let Some(l) = labels.first_mut() {
                    *l = Some(*b);
                }
            }
            Some(ValueRef::Map(by_stage)) if stages.len() > 1 => {
                for (k, v) in by_stage {
                    let field = format!("{at}in_progress.{}", to_json(k));
                    let (ValueRef::String(name), ValueRef::Boolean(b)) = (k, v) else {
                        return Err(err(&field, "expected a stage id and a boolean"));
                    };
                    let name = name.as_str().unwrap_or_default();
                    let Some(i) = stages.iter().position(|(s, _)| s == name) else {
                        return Err(err(&field, "not a stage this chunk recorded"));
                    };
                    labels[i] = Some(*b);
                }
            }
            Some(other) => {
                return Err(err(
                    &format!("{at}in_progress"),
                    format!(
                        "expected {}, found {}",
                        if stages.len() > 1 {
                            "a boolean or a map from stage to boolean"
                        } else {
                            "a boolean"
                        },
                        type_name(other)
                    ),
                ));
            }
        }
        frames.push(crate::exec::Frame { obs, labels });
    }
    Ok((frames, events))
}

/// An error reply: `{"error": str, "kind": str}`.
pub fn encode_error(kind: &str, message: &str) -> Vec<u8> {
    let mut buf = Vec::new();
    write_map_len(&mut buf, 2);
    write_str(&mut buf, "error");
    write_str(&mut buf, message);
    write_str(&mut buf, "kind");
    write_str(&mut buf, kind);
    buf
}

/// A robot's error reply: `{"error": str, "kind": str, "dims": [int, ...]}`, `dims` (the
/// action dimensions it concerns, e.g. the arm whose item slipped) only when the error is not
/// the whole robot's.
pub fn encode_robot_error(e: &crate::exec::RobotError) -> Vec<u8> {
    let Some(dims) = &e.dims else {
        return encode_error(&e.kind, &e.message);
    };
    let mut buf = Vec::new();
    write_map_len(&mut buf, 3);
    write_str(&mut buf, "error");
    write_str(&mut buf, &e.message);
    write_str(&mut buf, "kind");
    write_str(&mut buf, &e.kind);
    write_str(&mut buf, "dims");
    write_json(
        &mut buf,
        &serde_json::Value::Array(dims.iter().map(|&d| d.into()).collect()),
    );
    buf
}

/// Reads a robot's error reply, with the dimensions it concerns when it names them (an
/// optional field: a driver that does not send it reports errors of the whole robot). A
/// `dims` that is not a list of dimensions is ignored, and said so in the message; one that
/// names no dimension a moving arm owns is the whole robot's (the region's merger decides).
pub fn decode_robot_error(payload: &[u8]) -> crate::exec::RobotError {
    let (kind, message) = decode_error(payload);
    let e = crate::exec::RobotError::new(&kind, message);
    let Ok(v) = parse(payload) else { return e };
    let Ok(map) = entries(&v, "$") else { return e };
    let Some(raw) = get(map, "dims") else {
        return e;
    };
    let dims: Option<Vec<usize>> = match raw {
        ValueRef::Array(items) => items
            .iter()
            .map(|item| match item {
                ValueRef::Integer(n) => n.as_u64().and_then(|n| usize::try_from(n).ok()),
                _ => None,
            })
            .collect(),
        _ => None,
    };
    match dims {
        Some(dims) if !dims.is_empty() => e.on_dims(dims),
        _ => {
            let note = format!(
                " (dims ignored: expected a list of dimensions, found {})",
                to_json(raw)
            );
            crate::exec::RobotError {
                message: e.message.clone() + &note,
                ..e
            }
        }
    }
}

/// Reads an error reply as (kind, message); anything else is shown as best it can be.
pub fn decode_error(payload: &[u8]) -> (String, String) {
    let Ok(v) = parse(payload) else {
        return (
            "error".into(),
            String::from_utf8_lossy(payload).into_owned(),
        );
    };
    let Ok(map) = entries(&v, "$") else {
        return ("error".into(), to_json(&v).to_string());
    };
    let text = |k: &str| {
        get(map, k).and_then(|v| match v {
            ValueRef::String(s) => s.as_str().map(str::to_owned),
            _ => None,
        })
    };
    (
        text("kind").unwrap_or_else(|| "error".into()),
        text("error").unwrap_or_else(|| to_json(&v).to_string()),
    )
}
