//! Reading datasets back: the rows `head fit` fits a head on, and every frame (images
//! decoded) for a detector's fit.

use super::*;

/// The rows of a dataset's data files that a head is fitted on: `observation.vla_features`,
/// `subtask.in_progress`, `episode_index`.
pub fn read_for_fit(dir: &Path) -> io::Result<crate::signal::head::fit::Data> {
    use arrow_array::Array;
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float32Type, Int64Type};
    let bad = |m: String| io::Error::new(io::ErrorKind::InvalidData, m);
    let files = data_files(dir)?;
    let mut data = crate::signal::head::fit::Data {
        features: Vec::new(),
        dim: 0,
        labels: Vec::new(),
        episodes: Vec::new(),
        outputs: Vec::new(),
    };
    for f in files {
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(&f)?,
        )
        .and_then(|b| b.build())
        .map_err(|e| bad(format!("{}: {e}", f.display())))?;
        for batch in reader {
            let batch = batch.map_err(|e| bad(format!("{}: {e}", f.display())))?;
            let col = |name: &str| {
                batch.column_by_name(name).ok_or_else(|| {
                    bad(format!(
                        "{}: no column `{name}` (record with features: `--sim-features`, or a VLA that sends them)",
                        f.display()
                    ))
                })
            };
            let feats = col("observation.vla_features")?.as_fixed_size_list();
            let dim = feats.value_length() as usize;
            data.dim = dim;
            data.features.extend(
                feats
                    .values()
                    .as_primitive::<Float32Type>()
                    .values()
                    .iter()
                    .copied(),
            );
            let labels = col("subtask.in_progress")?.as_primitive::<Int64Type>();
            data.labels
                .extend(labels.values().iter().map(|&l| l as f32));
            let eps = col("episode_index")?.as_primitive::<Int64Type>();
            data.episodes.extend(eps.values().iter().map(|&e| e as u32));
            if feats.len() != labels.len() {
                return Err(bad(format!(
                    "{}: columns of different lengths",
                    f.display()
                )));
            }
        }
    }
    if data.features.iter().any(|v| !v.is_finite()) {
        return Err(bad(
            "some frames have no features (their reply carried none)".into(),
        ));
    }
    Ok(data)
}

/// One frame of a dataset as [`for_each_frame`] reads it.
pub struct FrameView<'a> {
    pub episode: u32,
    /// The episode's task (the stage's prompt).
    pub task: &'a str,
    pub state: &'a [f32],
    /// Each camera's image, RGB, height × width × 3.
    pub images: &'a [DecodedImage],
    /// `subtask.in_progress`.
    pub in_progress: bool,
    /// `subtask.label_source` (`truth`, `operator`, …), where the dataset has it.
    pub label_source: Option<&'a str>,
}

/// A camera image decoded from a dataset's PNG bytes.
pub struct DecodedImage {
    pub camera: String,
    /// `[height, width, 3]`.
    pub shape: Vec<usize>,
    pub rgb: Vec<u8>,
}

/// What a dataset holds, as [`for_each_frame`] found it.
pub struct DatasetInfo {
    /// The cameras (`observation.images.NAME`), in the data files' column order.
    pub cameras: Vec<String>,
    pub state_dim: usize,
    /// The names of the state's values (`names` of `observation.state`), if it has them.
    pub state_names: Option<Vec<String>>,
    /// Frames per second (`fps` of `meta/info.json`).
    pub fps: f64,
    pub frames: usize,
    /// How the frames' labels were made (`truth`, `operator`, `transition`), with their counts.
    pub label_sources: BTreeMap<String, usize>,
}

/// The cameras and state width of a dataset, from `meta/info.json`.
pub fn dataset_info(dir: &Path) -> io::Result<DatasetInfo> {
    let bad = |m: String| io::Error::new(io::ErrorKind::InvalidData, m);
    let path = dir.join("meta/info.json");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| io::Error::new(e.kind(), format!("{}: {e}", path.display())))?;
    let info: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(format!("{}: {e}", path.display())))?;
    let features = info["features"]
        .as_object()
        .ok_or_else(|| bad(format!("{}: no `features`", path.display())))?;
    let mut cameras: Vec<String> = features
        .iter()
        .filter(|(_, f)| f["dtype"] == "image")
        .filter_map(|(k, _)| k.strip_prefix("observation.images.").map(str::to_owned))
        .collect();
    cameras.sort();
    let state_dim = features
        .get("observation.state")
        .and_then(|f| f["shape"][0].as_u64())
        .ok_or_else(|| {
            bad(format!(
                "{}: no `observation.state` feature",
                path.display()
            ))
        })? as usize;
    // LeRobot writes `names` as a list, or as a map with one list (`{"motors": [...]}`).
    let names = &features["observation.state"]["names"];
    let names = names
        .as_object()
        .filter(|m| m.len() == 1)
        .and_then(|m| m.values().next())
        .unwrap_or(names);
    let state_names = names
        .as_array()
        .and_then(|v| {
            v.iter()
                .map(|n| n.as_str().map(str::to_owned))
                .collect::<Option<Vec<_>>>()
        })
        .filter(|v| v.len() == state_dim);
    let fps = info["fps"]
        .as_f64()
        .filter(|f| f.is_finite() && *f > 0.0)
        .ok_or_else(|| bad(format!("{}: no positive `fps`", path.display())))?;
    Ok(DatasetInfo {
        cameras,
        state_dim,
        state_names,
        fps,
        frames: 0,
        label_sources: BTreeMap::new(),
    })
}

/// Reads every frame of a LeRobot dataset (`--record`'s, or one of the same features) in
/// order, decoding its camera images, and hands each to `f`. The label is
/// `subtask.in_progress`; each episode's task comes from `meta/tasks.parquet` by `task_index`.
pub fn for_each_frame(
    dir: &Path,
    mut f: impl FnMut(&FrameView<'_>) -> io::Result<()>,
) -> io::Result<DatasetInfo> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float32Type, Int64Type};
    let bad = |m: String| io::Error::new(io::ErrorKind::InvalidData, m);
    let mut info = dataset_info(dir)?;
    let tasks = read_tasks(dir)?;
    let mut images: Vec<DecodedImage> = info
        .cameras
        .iter()
        .map(|c| DecodedImage {
            camera: c.clone(),
            shape: Vec::new(),
            rgb: Vec::new(),
        })
        .collect();
    for file in data_files(dir)? {
        let at = |e: &dyn std::fmt::Display| bad(format!("{}: {e}", file.display()));
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(&file)?,
        )
        .and_then(|b| b.build())
        .map_err(|e| at(&e))?;
        for batch in reader {
            let batch = batch.map_err(|e| at(&e))?;
            let col = |name: &str| {
                batch
                    .column_by_name(name)
                    .ok_or_else(|| at(&format!("no column `{name}`")))
            };
            let state = col("observation.state")?.as_fixed_size_list();
            if state.value_length() as usize != info.state_dim {
                return Err(at(&format!(
                    "`observation.state` has {} values, meta/info.json says {}",
                    state.value_length(),
                    info.state_dim
                )));
            }
            let state_values = state.values().as_primitive::<Float32Type>().values();
            let labels = col("subtask.in_progress")?.as_primitive::<Int64Type>();
            let episodes = col("episode_index")?.as_primitive::<Int64Type>();
            let task_index = col("task_index")?.as_primitive::<Int64Type>();
            let sources = batch
                .column_by_name("subtask.label_source")
                .map(|c| c.as_string::<i32>().clone());
            let cams: Vec<_> = info
                .cameras
                .iter()
                .map(|c| {
                    col(&format!("observation.images.{c}"))
                        .map(|a| a.as_struct().column_by_name("bytes").cloned())
                })
                .collect::<io::Result<_>>()?;
            for row in 0..batch.num_rows() {
                for (img, bytes) in images.iter_mut().zip(&cams) {
                    let bytes = bytes
                        .as_ref()
                        .ok_or_else(|| {
                            at(&format!(
                                "`observation.images.{}` has no `bytes`",
                                img.camera
                            ))
                        })?
                        .as_binary::<i32>();
                    decode_png(bytes.value(row), img)
                        .map_err(|e| at(&format!("row {row}, {}: {e}", img.camera)))?;
                }
                let t = task_index.value(row);
                let task = tasks.get(&t).ok_or_else(|| {
                    at(&format!(
                        "row {row}: task_index {t} is not in meta/tasks.parquet"
                    ))
                })?;
                let d = info.state_dim;
                let label = labels.value(row);
                if label != 0 && label != 1 {
                    return Err(at(&format!(
                        "row {row}: `subtask.in_progress` is {label}, not 0 or 1"
                    )));
                }
                let label_source = sources.as_ref().map(|s| s.value(row));
                if let Some(s) = label_source {
                    *info.label_sources.entry(s.to_owned()).or_default() += 1;
                }
                f(&FrameView {
                    episode: episodes.value(row) as u32,
                    task,
                    state: &state_values[(state.value_offset(row) as usize)..][..d],
                    images: &images,
                    in_progress: label == 1,
                    label_source,
                })?;
                info.frames += 1;
            }
        }
    }
    Ok(info)
}

/// The data files of a dataset, in order, without hidden (temporary) files.
fn data_files(dir: &Path) -> io::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let data = dir.join("data");
    for chunk in std::fs::read_dir(&data)
        .map_err(|e| io::Error::new(e.kind(), format!("{}: {e}", data.display())))?
    {
        let chunk = chunk?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk)? {
            let f = f?.path();
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if name.ends_with(".parquet") && !name.starts_with('.') {
                files.push(f);
            }
        }
    }
    files.sort();
    Ok(files)
}

/// `task_index` → task, from `meta/tasks.parquet` (the task as a column, or as pandas' index
/// column `__index_level_0__`).
fn read_tasks(dir: &Path) -> io::Result<std::collections::HashMap<i64, String>> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::Int64Type;
    let path = dir.join("meta/tasks.parquet");
    let at = |e: &dyn std::fmt::Display| {
        io::Error::new(
            io::ErrorKind::InvalidData,
            format!("{}: {e}", path.display()),
        )
    };
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
        std::fs::File::open(&path).map_err(|e| at(&e))?,
    )
    .and_then(|b| b.build())
    .map_err(|e| at(&e))?;
    let mut out = std::collections::HashMap::new();
    for batch in reader {
        let batch = batch.map_err(|e| at(&e))?;
        let task = batch
            .column_by_name("task")
            .or_else(|| batch.column_by_name("__index_level_0__"))
            .ok_or_else(|| at(&"no `task` column"))?
            .as_string::<i32>();
        let index = batch
            .column_by_name("task_index")
            .ok_or_else(|| at(&"no `task_index` column"))?
            .as_primitive::<Int64Type>();
        for r in 0..batch.num_rows() {
            out.insert(index.value(r), task.value(r).to_owned());
        }
    }
    Ok(out)
}

/// Decodes PNG bytes into `img` as RGB (RGBA loses its alpha; grey becomes three channels).
fn decode_png(bytes: &[u8], img: &mut DecodedImage) -> Result<(), String> {
    let mut dec = png::Decoder::new(io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = dec.read_info().map_err(|e| e.to_string())?;
    let mut buf = vec![0; reader.output_buffer_size().ok_or("image too large")?];
    let out = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    let (w, h) = (out.width as usize, out.height as usize);
    let channels = match out.color_type {
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        other => return Err(format!("colour type {other:?}")),
    };
    img.shape = vec![h, w, 3];
    img.rgb.clear();
    img.rgb.reserve(h * w * 3);
    for y in 0..h {
        let line = &buf[y * out.line_size..][..w * channels];
        for px in line.chunks_exact(channels) {
            match channels {
                3 | 4 => img.rgb.extend_from_slice(&px[..3]),
                _ => img.rgb.extend_from_slice(&[px[0]; 3]),
            }
        }
    }
    Ok(())
}
