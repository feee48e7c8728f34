//! The detector's unit tests: configuration, loading, scoring and preprocessing.

use super::*;
use std::collections::BTreeSet;

struct Obs {
    state: Vec<f32>,
    images: Vec<(String, Vec<usize>, Vec<u8>)>,
}

impl Detector {
    fn score_obs(&self, o: &Obs, prompt: &str) -> Result<Scored, DetectorError> {
        let images: Vec<ImageRef<'_>> = o
            .images
            .iter()
            .map(|(name, shape, data)| ImageRef { name, shape, data })
            .collect();
        self.score(&o.state, &images, prompt)
    }
}

fn cfg() -> Config {
    Config::new(
        [8, 12],
        vec!["cam_high".into(), "cam_left_wrist".into()],
        4,
        vec!["Pick up the cube".into(), "Hand it over".into()],
        vec!["p".into(), "lifted".into()],
    )
}

/// One network's weights with a pattern (not random: the test needs no seed); `k` makes
/// another pattern.
fn member(cfg: &Config, k: usize) -> Net {
    Net {
        params: cfg
            .net_tensors()
            .into_iter()
            .map(|(_, shape)| {
                let n: usize = shape.iter().product();
                let v: Vec<f32> = (0..n)
                    .map(|i| (((i + 13 * k) * 37 % 101) as f32 - 50.0) / 500.0)
                    .collect();
                Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
            })
            .collect(),
        encoder: None,
    }
}

fn net(cfg: &Config) -> Vec<Net> {
    (0..cfg.members).map(|k| member(cfg, k)).collect()
}

fn obs(level: u8) -> Obs {
    let image = |name: &str| (name.to_owned(), vec![3, 16, 24], vec![level; 3 * 16 * 24]);
    Obs {
        state: vec![0.1, 0.2, 0.3, 0.4, 9.0],
        images: vec![
            image("cam_high"),
            image("cam_left_wrist"),
            image("cam_right_wrist"),
        ],
    }
}

#[test]
fn a_detector_reading_state_by_name_reads_the_robots_values_of_those_names() {
    let mut c = cfg();
    c.state_names = Some(["b", "d", "a", "c"].map(String::from).to_vec());
    let mut d = Detector::new(c.clone(), net(&c)).unwrap();
    // The robot reports them in another order, among others.
    let robot = ["a", "b", "c", "d", "e"].map(String::from);
    d.bind_state(&robot).unwrap();
    assert_eq!(d.config().state_index, Some(vec![1, 3, 0, 2]));
    assert_eq!(
        d.config().read_state(&[0.0, 1.0, 2.0, 3.0, 4.0]),
        [1.0, 3.0, 0.0, 2.0]
    );
    // The names it misses, in its order.
    let mut d = Detector::new(c.clone(), net(&c)).unwrap();
    let short = ["a", "c", "x"].map(String::from);
    assert_eq!(
        d.bind_state(&short),
        Err(vec!["b".to_owned(), "d".to_owned()])
    );
    // A detector that names no values is left as it is.
    let plain = cfg();
    let mut d = Detector::new(plain.clone(), net(&plain)).unwrap();
    d.bind_state(&short).unwrap();
    assert_eq!(d.config().state_index, None);
    // Names and width must agree, each name once.
    let mut bad = cfg();
    bad.state_names = Some(["a", "a", "b", "c"].map(String::from).to_vec());
    assert!(Detector::new(bad.clone(), net(&bad)).is_err());
    bad.state_names = Some(["a"].map(String::from).to_vec());
    assert!(Detector::new(bad.clone(), net(&bad)).is_err());
}

#[test]
fn downscaling_averages_areas_in_either_layout() {
    // 2×4 → 1×2: each output pixel averages a 2×2 block, per channel.
    let chw: Vec<u8> = (0..24).map(|i| i as u8 * 10).collect();
    let mut out = vec![0; 6];
    let l = Layout {
        height: 2,
        width: 4,
        chw: true,
    };
    downscale(&chw, l, [1, 2], &mut out);
    // Channel 0 holds 0..8 (×10): blocks {0,1,4,5} and {2,3,6,7}.
    assert_eq!(out[..2], [25, 45]);
    // The same image channels-last gives the same result.
    let mut hwc = vec![0u8; 24];
    for c in 0..3 {
        for i in 0..8 {
            hwc[i * 3 + c] = chw[c * 8 + i];
        }
    }
    let mut out2 = vec![0; 6];
    downscale(&hwc, Layout { chw: false, ..l }, [1, 2], &mut out2);
    assert_eq!(out, out2);
    // Uneven areas, in both layouts, against the definition computed directly.
    let (sh, sw, h, w) = (7, 10, 3, 4);
    let src: Vec<u8> = (0..3 * sh * sw).map(|i| (i * 37 % 251) as u8).collect();
    for chw in [true, false] {
        let l = Layout {
            height: sh,
            width: sw,
            chw,
        };
        let mut got = vec![0; 3 * h * w];
        downscale(&src, l, [h, w], &mut got);
        for c in 0..3 {
            for oy in 0..h {
                for ox in 0..w {
                    let (y0, y1) = (oy * sh / h, (oy + 1) * sh / h);
                    let (x0, x1) = (ox * sw / w, (ox + 1) * sw / w);
                    let mut sum = 0u32;
                    for y in y0..y1 {
                        for x in x0..x1 {
                            let i = if chw {
                                (c * sh + y) * sw + x
                            } else {
                                (y * sw + x) * 3 + c
                            };
                            sum += u32::from(src[i]);
                        }
                    }
                    let n = ((y1 - y0) * (x1 - x0)) as u32;
                    assert_eq!(got[(c * h + oy) * w + ox], ((sum + n / 2) / n) as u8);
                }
            }
        }
    }
    // Upscaling repeats pixels.
    let mut big = vec![0; 3 * 4 * 8];
    downscale(&chw, l, [4, 8], &mut big);
    assert_eq!(big[0], 0);
    assert_eq!(big[8 * 4 - 1], 70);
}

#[test]
fn a_detector_round_trips_with_its_configuration_and_scores_per_prompt() {
    let c = cfg();
    let d = Detector::new(c.clone(), net(&c)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("det.safetensors");
    d.save(&path).unwrap();
    let back = Detector::load(&path).unwrap();
    assert_eq!(back.config(), &c);
    let a = d.score_obs(&obs(200), "Pick up the cube").unwrap();
    assert_eq!(back.score_obs(&obs(200), "Pick up the cube").unwrap(), a);
    assert!((0.0..=1.0).contains(&a.p));
    assert_eq!(a.outputs.keys().collect::<Vec<_>>(), ["lifted"]);
    // Another prompt reads other columns; other pixels give another p.
    let b = d.score_obs(&obs(200), "Hand it over").unwrap();
    assert_ne!(a.p, b.p);
    assert_ne!(d.score_obs(&obs(10), "Pick up the cube").unwrap().p, a.p);
}

#[test]
fn an_ensemble_scores_the_combination_of_its_members_and_round_trips() {
    let one = cfg();
    let mut c = one.clone();
    c.members = 3;
    let d = Detector::new(c.clone(), net(&c)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("det.safetensors");
    d.save(&path).unwrap();
    let back = Detector::load(&path).unwrap();
    assert_eq!(back.config(), &c);
    assert_eq!(back.nets().len(), 3);
    // Each member alone, as a detector of one network.
    let alone: Vec<Scored> = (0..3)
        .map(|k| {
            Detector::new(one.clone(), vec![member(&one, k)])
                .unwrap()
                .score_obs(&obs(120), "Hand it over")
                .unwrap()
        })
        .collect();
    assert!(alone[0].p != alone[1].p && alone[1].p != alone[2].p);
    let sorted = |f: &dyn Fn(&Scored) -> f64| {
        let mut v: Vec<f64> = alone.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    // `all` (the default, not written): p is the largest; other outputs the median.
    let got = back.score_obs(&obs(120), "Hand it over").unwrap();
    assert_eq!(got.p, sorted(&|s| s.p)[2], "{alone:?}");
    assert_eq!(got.outputs["lifted"], sorted(&|s| s.outputs["lifted"])[1]);
    let bytes = std::fs::read(&path).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    assert!(!meta.metadata().as_ref().unwrap()[META_KEY].contains("combine"));
    // `median`, written and read back.
    let mut m = c.clone();
    m.combine = Combine::Median;
    Detector::new(m.clone(), back.nets().to_vec())
        .unwrap()
        .save(&path)
        .unwrap();
    let back = Detector::load(&path).unwrap();
    assert_eq!(back.config(), &m);
    let got = back.score_obs(&obs(120), "Hand it over").unwrap();
    assert_eq!(got.p, sorted(&|s| s.p)[1], "{alone:?}");
    assert_eq!("median".parse::<Combine>(), Ok(Combine::Median));
    assert_eq!(
        "mean".parse::<Combine>().unwrap_err(),
        "`mean` is not a combination: `all` or `median`"
    );
    // Member 0 keeps the names of a file of one network; the others are prefixed.
    let bytes = std::fs::read(&path).unwrap();
    let names = safetensors::SafeTensors::deserialize(&bytes)
        .unwrap()
        .names()
        .into_iter()
        .map(str::to_owned)
        .collect::<BTreeSet<String>>();
    assert!(names.contains("conv1.weight") && names.contains("member2.fc2.bias"));
    assert_eq!(names.len(), 3 * one.net_tensors().len());
    // A file of one network says nothing of members.
    Detector::new(one.clone(), net(&one))
        .unwrap()
        .save(&path)
        .unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    assert!(!meta.metadata().as_ref().unwrap()[META_KEY].contains("members"));
    // A file whose configuration says more members than it holds networks for.
    Detector {
        cfg: c.clone(),
        nets: net(&one),
        path: PathBuf::new(),
    }
    .save(&path)
    .unwrap();
    let err = Detector::load(&path).unwrap_err().to_string();
    assert!(err.contains("no tensor `member1.conv1.weight`"), "{err}");
    // Networks that are not the configuration's members, and a member count out of range.
    let err = Detector::new(c.clone(), net(&one)).unwrap_err().to_string();
    assert_eq!(err, "weights: 1 networks for a configuration of 3 members");
    c.members = 0;
    let err = Detector::new(c, Vec::new()).unwrap_err().to_string();
    assert!(
        err.contains("`members` must be between 1 and 16, found 0"),
        "{err}"
    );
}

#[test]
fn the_median_of_an_even_count_is_the_mean_of_the_middle_two() {
    assert_eq!(median(&mut [0.9]), 0.9);
    assert_eq!(median(&mut [1.0, 0.0, 0.1]), 0.1);
    assert_eq!(median(&mut [1.0, 0.2, 0.0, 0.4]), 0.30000000000000004);
}

#[test]
fn observations_that_do_not_fit_name_the_field() {
    let c = cfg();
    let d = Detector::new(c.clone(), net(&c)).unwrap();
    let err = |o: &Obs, prompt: &str| match d.score_obs(o, prompt).unwrap_err() {
        DetectorError::Input { field, message } => format!("{field}: {message}"),
        other => panic!("{other}"),
    };
    assert_eq!(
        err(&obs(1), "Pour"),
        "prompt: `Pour` is not one of the detector's prompts"
    );
    let mut o = obs(1);
    o.images.remove(1);
    assert!(err(&o, "Hand it over").starts_with("images.cam_left_wrist: missing"));
    let mut o = obs(1);
    o.images[0].1 = vec![16, 24];
    assert!(err(&o, "Hand it over").starts_with("images.cam_high: shape [16, 24]"));
    let mut o = obs(1);
    o.images[0].2 = vec![0; 5];
    assert!(err(&o, "Hand it over").starts_with("images.cam_high: 5 bytes"));
    let mut o = obs(1);
    o.state.truncate(2);
    assert_eq!(
        err(&o, "Hand it over"),
        "state: the detector reads 4 values, found 2"
    );
}

#[test]
fn bad_files_say_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.safetensors");
    let load = |p: &Path| Detector::load(p).unwrap_err().to_string();
    std::fs::write(&path, b"garbage").unwrap();
    assert!(
        load(&path).contains("not a safetensors file"),
        "{}",
        load(&path)
    );
    // A completion head has no configuration.
    crate::signal::head::Head::new(&[0.5; 4], 0.0)
        .unwrap()
        .save(&path)
        .unwrap();
    assert!(load(&path).contains("no `seqrun.detector` configuration"));
    // A configuration that does not match the weights.
    let c = cfg();
    let d = Detector::new(c.clone(), net(&c)).unwrap();
    let mut other = c.clone();
    other.hidden = 32;
    let wrong = Detector {
        cfg: other,
        nets: d.nets.clone(),
        path: PathBuf::new(),
    };
    wrong.save(&path).unwrap();
    assert!(
        load(&path).contains("`fc1.weight` must have shape [32,"),
        "{}",
        load(&path)
    );
    // An unknown architecture.
    let mut other = c.clone();
    other.version = 9;
    let wrong = Detector {
        cfg: other,
        nets: d.nets.clone(),
        path: PathBuf::new(),
    };
    wrong.save(&path).unwrap();
    assert!(
        load(&path).contains("version 9 is not known"),
        "{}",
        load(&path)
    );
}
