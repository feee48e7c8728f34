//! Wire format v1 against bytes made by Python's msgpack + numpy (`examples/make_wire_vectors.py`):
//! decoded, checked, and re-encoded byte for byte.

use bytes::Bytes;
use seqrun::transport::wire;

fn vectors() -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string("tests/wire/vectors.json").unwrap();
    serde_json::from_str(&text).unwrap()
}

fn bytes(v: &serde_json::Value) -> Bytes {
    Bytes::from(std::fs::read(format!("tests/wire/{}", v["file"].as_str().unwrap())).unwrap())
}

fn of_kind(kind: &str) -> Vec<serde_json::Value> {
    let all: Vec<_> = vectors()
        .into_iter()
        .filter(|v| v["kind"] == kind)
        .collect();
    assert!(!all.is_empty(), "no {kind} vectors");
    all
}

#[test]
fn every_valid_message_reencodes_byte_for_byte() {
    for v in vectors()
        .iter()
        .filter(|v| v["kind"] != "bad_reply" && v["kind"] != "bad_home")
    {
        let b = bytes(v);
        let parsed = wire::parse(&b).unwrap();
        let mut out = Vec::new();
        wire::write_value(&mut out, &parsed);
        assert!(out == b[..], "{}", v["file"]);
    }
}

#[test]
fn observations_decode_and_encode_like_python() {
    for v in of_kind("observation") {
        let b = bytes(&v);
        let (obs, prompt) = wire::decode_observation(&b).unwrap();
        assert_eq!(prompt.as_deref(), v["prompt"].as_str());
        let state: Vec<f32> = v["state"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(obs.state, state);
        let names: Vec<&str> = obs.images.iter().map(|i| i.name.as_str()).collect();
        assert_eq!(names, ["cam_high", "cam_left_wrist", "cam_right_wrist"]);
        for img in &obs.images {
            let e = &v["images"][img.name.as_str()];
            let shape: Vec<usize> = e["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .collect();
            assert_eq!(img.shape, shape);
            let sum: u64 = img.data.iter().map(|&x| u64::from(x)).sum();
            assert_eq!(sum, e["sum"].as_u64().unwrap());
            // Not copied: the image is a window into the received buffer.
            let start = img.data.as_ptr() as usize - b.as_ptr() as usize;
            assert!(start + img.data.len() <= b.len());
        }
        let again = wire::encode_observation(&obs, prompt.as_deref());
        assert!(
            again == b[..],
            "{}: typed encoding differs from Python's",
            v["file"]
        );
        // In pieces, the same bytes; the large images are the observation's own buffers.
        let pieces = wire::observation_pieces(&obs, prompt.as_deref());
        let mut joined = Vec::new();
        for p in &pieces {
            match p {
                wire::Piece::Written(w) => joined.extend_from_slice(w),
                wire::Piece::Shared(s) => {
                    assert!(s.len() >= wire::SHARE_FROM);
                    assert!(
                        obs.images.iter().any(|i| i.data.as_ptr() == s.as_ptr()),
                        "a shared piece that is a copy"
                    );
                    joined.extend_from_slice(s);
                }
            }
        }
        assert!(joined == b[..], "{}: the pieces differ", v["file"]);
        let large = obs
            .images
            .iter()
            .filter(|i| i.data.len() >= wire::SHARE_FROM);
        let shared = pieces
            .iter()
            .filter(|p| matches!(p, wire::Piece::Shared(_)));
        assert_eq!(shared.count(), large.count(), "{}", v["file"]);
        // And as a zenoh payload, the same bytes again.
        let z = seqrun::transport::peer::observation_payload(&obs, prompt.as_deref());
        assert!(
            z.to_bytes()[..] == b[..],
            "{}: the zenoh payload differs",
            v["file"]
        );
    }
}

#[test]
fn replies_decode_f4_f8_and_numpy_scalars() {
    for v in of_kind("reply") {
        let b = bytes(&v);
        let (reply, events) =
            wire::decode_reply(&b, 14).unwrap_or_else(|e| panic!("{}: {e}", v["file"]));
        assert!(events.is_empty());
        assert_eq!(reply.p, v["p"].as_f64(), "{}", v["file"]);
        assert_eq!(
            reply.actions.horizon,
            v["horizon"].as_u64().unwrap() as usize
        );
        let first: Vec<f32> = v["first"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(&reply.actions.data[..14], &first[..], "{}", v["file"]);
        assert_eq!(
            serde_json::Value::Object(reply.extra.clone()),
            v["extra"],
            "{}",
            v["file"]
        );
        let outputs = serde_json::to_value(&reply.outputs).unwrap();
        let expected = match &v["outputs"] {
            serde_json::Value::Null => serde_json::json!({}),
            o => o.clone(),
        };
        assert_eq!(outputs, expected, "{}", v["file"]);
        if v["reencode"] == true {
            assert!(
                wire::encode_reply(&reply, &[]) == b[..],
                "{}: typed encoding differs",
                v["file"]
            );
        }
    }
}

#[test]
fn malformed_replies_are_rejected_naming_the_field() {
    for v in of_kind("bad_reply") {
        let b = bytes(&v);
        match wire::decode_reply(&b, 14) {
            Ok(_) => panic!("{} was accepted", v["file"]),
            Err(e) => assert_eq!(e.field, v["field"].as_str().unwrap(), "{}: {e}", v["file"]),
        }
    }
}

#[test]
fn random_bytes_and_mutated_messages_never_panic() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let samples: Vec<Bytes> = vectors().iter().map(bytes).collect();
    for i in 0..5000 {
        let mut m = samples[i % samples.len()].to_vec();
        match rng.random_range(0..3) {
            0 => {
                for _ in 0..rng.random_range(1..6) {
                    let j = rng.random_range(0..m.len());
                    m[j] = rng.random();
                }
            }
            1 => m.truncate(rng.random_range(0..m.len())),
            _ => m = (0..rng.random_range(0..64)).map(|_| rng.random()).collect(),
        }
        let m = Bytes::from(m);
        let _ = wire::decode_reply(&m, 14);
        let _ = wire::decode_observation(&m);
        let _ = wire::decode_execute(&m);
        let _ = wire::decode_ack(&m);
    }
}

/// A message as the wire schema describes it: bin as a string.
fn schema_json(v: &rmpv::ValueRef<'_>) -> serde_json::Value {
    use rmpv::ValueRef as V;
    match v {
        V::Binary(b) => serde_json::Value::String(format!("<{} bytes>", b.len())),
        V::Array(items) => serde_json::Value::Array(items.iter().map(schema_json).collect()),
        V::Map(m) => serde_json::Value::Object(
            m.iter()
                .map(|(k, v)| {
                    let key = match k {
                        V::Binary(b) => String::from_utf8_lossy(b).into_owned(),
                        V::String(s) => s.as_str().unwrap().to_owned(),
                        other => panic!("key {other:?}"),
                    };
                    (key, schema_json(v))
                })
                .collect(),
        ),
        other => wire::to_json(other),
    }
}

fn validator(def: &str) -> jsonschema::Validator {
    let mut schema: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string("schema/wire.schema.json").unwrap()).unwrap();
    schema["$ref"] = serde_json::Value::String(format!("#/$defs/{def}"));
    jsonschema::validator_for(&schema).unwrap()
}

#[test]
fn the_wire_schema_describes_the_vectors() {
    for (kind, def) in [("observation", "Observation"), ("reply", "VlaReply")] {
        let val = validator(def);
        for v in of_kind(kind) {
            let b = bytes(&v);
            let json = schema_json(&wire::parse(&b).unwrap());
            let errors: Vec<String> = val.iter_errors(&json).map(|e| e.to_string()).collect();
            assert!(errors.is_empty(), "{}: {errors:?}", v["file"]);
        }
    }
    let reply = validator("VlaReply");
    for file in [
        "bad_p_above_one",
        "bad_int_dtype",
        "bad_p_string",
        "bad_output_string",
        "bad_outputs_not_a_map",
    ] {
        let b = std::fs::read(format!("tests/wire/{file}.msgpack")).unwrap();
        let json = schema_json(&wire::parse(&b).unwrap());
        assert!(!reply.is_valid(&json), "the schema accepts {file}");
    }
    // The robot's messages, as the engine encodes them.
    let exec = wire::encode_execute(&[0.5; 28], 14);
    assert!(validator("ExecuteCommand").is_valid(&schema_json(&wire::parse(&exec).unwrap())));
    let one = [("kinder#1".to_owned(), "Pick up the kinder".to_owned())];
    let rec = seqrun::exec::Recording {
        stages: &one,
        rows: &[1],
    };
    let exec = wire::encode_execute_recorded(&[0.5; 28], 14, rec);
    assert!(validator("ExecuteCommand").is_valid(&schema_json(&wire::parse(&exec).unwrap())));
    let home = wire::encode_home(&[0.0; 14]);
    assert!(validator("HomeCommand").is_valid(&schema_json(&wire::parse(&home).unwrap())));
    let home = validator("HomeCommand");
    for v in of_kind("home") {
        let json = schema_json(&wire::parse(&bytes(&v)).unwrap());
        assert!(home.is_valid(&json), "{}", v["file"]);
    }
    for file in [
        "bad_home_dims_negative",
        "bad_home_dims_not_a_list",
        "bad_home_missing_pose",
    ] {
        let b = std::fs::read(format!("tests/wire/{file}.msgpack")).unwrap();
        let json = schema_json(&wire::parse(&b).unwrap());
        assert!(!home.is_valid(&json), "the schema accepts {file}");
    }
    let ack = wire::encode_ack(&[]);
    assert!(validator("Ack").is_valid(&schema_json(&wire::parse(&ack).unwrap())));
    let frame = seqrun::exec::Frame {
        obs: seqrun::exec::Observation {
            state: vec![0.0; 14],
            images: vec![seqrun::exec::Image {
                name: "cam_high".into(),
                shape: vec![3, 2, 2],
                data: Bytes::from(vec![7u8; 12]),
            }],
        },
        labels: vec![Some(false)],
    };
    let ack = wire::encode_frames(&[], &[frame], &["kinder#1".to_owned()]);
    assert!(validator("Ack").is_valid(&schema_json(&wire::parse(&ack).unwrap())));
    let stop = wire::encode_empty();
    assert!(validator("StopCommand").is_valid(&schema_json(&wire::parse(&stop).unwrap())));
}

#[test]
fn homing_commands_decode_and_encode_like_python() {
    for v in of_kind("home") {
        let b = bytes(&v);
        let wire::Command::Home { pose, dims } = wire::decode_home(&b).unwrap() else {
            panic!("{}: not a home command", v["file"])
        };
        let want: Vec<f32> = v["pose"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(pose, want, "{}", v["file"]);
        let want_dims: Option<Vec<usize>> = v["dims"]
            .as_array()
            .map(|d| d.iter().map(|x| x.as_u64().unwrap() as usize).collect());
        assert_eq!(dims, want_dims, "{}", v["file"]);
        // The engine writes what Python writes, byte for byte.
        let ours = match &dims {
            Some(d) => wire::encode_home_dims(&pose, d),
            None => wire::encode_home(&pose),
        };
        assert!(ours == b[..], "{}", v["file"]);
    }
}

#[test]
fn bad_homing_commands_are_refused_naming_the_field() {
    for v in of_kind("bad_home") {
        let e = wire::decode_home(&bytes(&v)).unwrap_err();
        assert_eq!(e.field, v["field"].as_str().unwrap(), "{}: {e}", v["file"]);
    }
}

#[test]
fn large_images_go_into_the_zenoh_payload_without_a_copy_and_decode_the_same() {
    let image = |name: &str, side: usize, level: u8| seqrun::exec::Image {
        name: name.into(),
        shape: vec![3, side, side],
        data: (0..3 * side * side)
            .map(|i| (i % 251) as u8 ^ level)
            .collect::<Vec<_>>()
            .into(),
    };
    let obs = seqrun::exec::Observation {
        state: vec![0.5; 14],
        images: vec![
            image("cam_high", 224, 0),
            image("cam_left_wrist", 224, 7),
            image("tiny", 8, 9),
        ],
    };
    let whole = wire::encode_observation(&obs, Some("Pick up the kinder"));
    let pieces = wire::observation_pieces(&obs, Some("Pick up the kinder"));
    let shared: Vec<&Bytes> = pieces
        .iter()
        .filter_map(|p| match p {
            wire::Piece::Shared(b) => Some(b),
            wire::Piece::Written(_) => None,
        })
        .collect();
    // The two large images are shared, the small one written inline.
    assert_eq!(shared.len(), 2);
    assert_eq!(shared[0].as_ptr(), obs.images[0].data.as_ptr());
    assert_eq!(shared[1].as_ptr(), obs.images[1].data.as_ptr());
    let z = seqrun::transport::peer::observation_payload(&obs, Some("Pick up the kinder"));
    assert!(
        z.slices().count() >= 4,
        "one buffer: the images were copied"
    );
    let bytes = Bytes::from(z.to_bytes().into_owned());
    assert!(bytes[..] == whole[..]);
    let (back, prompt) = wire::decode_observation(&bytes).unwrap();
    assert_eq!(prompt.as_deref(), Some("Pick up the kinder"));
    assert_eq!(back.state, obs.state);
    for (a, b) in back.images.iter().zip(&obs.images) {
        assert_eq!((&a.name, &a.shape, &a.data), (&b.name, &b.shape, &b.data));
    }
}

#[test]
fn a_robot_error_names_the_dimensions_it_concerns_and_the_field_is_optional() {
    let error = validator("ErrorReply");
    let slip = seqrun::exec::RobotError::new("dropped", "the item slipped from the gripper")
        .on_dims(vec![7, 8, 9, 10, 11, 12, 13]);
    let b = wire::encode_robot_error(&slip);
    assert!(error.is_valid(&schema_json(&wire::parse(&b).unwrap())));
    assert_eq!(wire::decode_robot_error(&b), slip);
    // A driver that does not know the field: the whole robot's error, as before.
    let whole = wire::encode_error("estop", "the e-stop is pressed");
    assert!(error.is_valid(&schema_json(&wire::parse(&whole).unwrap())));
    let e = wire::decode_robot_error(&whole);
    assert_eq!((e.kind.as_str(), e.dims), ("estop", None));
    // `dims` that is not a list of dimensions is ignored, and the message says so.
    let mut bad = Vec::new();
    rmpv::encode::write_value(
        &mut bad,
        &rmpv::Value::Map(vec![
            ("error".into(), "slipped".into()),
            ("kind".into(), "dropped".into()),
            ("dims".into(), "right".into()),
        ]),
    )
    .unwrap();
    assert!(!error.is_valid(&schema_json(&wire::parse(&bad).unwrap())));
    let e = wire::decode_robot_error(&bad);
    assert_eq!(e.dims, None);
    assert_eq!(
        e.message,
        r#"slipped (dims ignored: expected a list of dimensions, found "right")"#
    );
}
