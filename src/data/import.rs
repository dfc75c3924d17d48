//! `cknet import`: a folder of recorded episodes (frames, controls, optional states) into a dataset.
//!
//! The layout (docs/FORMAT.md, "Import layout"):
//!
//! ```text
//! DIR/meta.json            optional: {"name", "dt", "controls": [{"name", "low", "high"}]}
//! DIR/<episode>/000000.png frames, PNG or JPEG, RGB or gray, one size per episode
//! DIR/<episode>/controls.csv (or controls.npy)  one row per transition, a header naming the columns
//! DIR/<episode>/states.csv optional: one row per frame, named columns (read-outs and evaluation)
//! ```
//!
//! Two passes. The first reads every episode's controls, states and image headers and checks them,
//! so that bad input is refused, naming the file and the row or frame, before anything is written.
//! The second decodes and preprocesses the frames one episode at a time (its frames in parallel)
//! and streams them into the split files, so memory is bounded by one episode, not the dataset. The
//! splits are written into a temporary folder beside `--out`, which is renamed into place only when
//! all three are complete: an import that fails leaves nothing behind.

use super::dataset::{DatasetMeta, Split, FORMAT_NAME, FORMAT_VERSION};
use super::{Error, Result};
use crate::env::Preprocess;
use crate::system::{ControlSpec, SystemSpec};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rayon::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What `cknet import` is asked to do.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    pub from: PathBuf,
    pub out: PathBuf,
    pub preprocess: Preprocess,
    /// Shares of the episodes in the test and validation splits (the rest trains).
    pub test_share: f64,
    pub val_share: f64,
    /// Seeds the episodes' assignment to splits.
    pub seed: u64,
    /// Frame period in seconds [default: meta.json's].
    pub dt: Option<f64>,
    /// The system's name [default: meta.json's, else the folder's name].
    pub name: Option<String>,
    /// The frame stack the dataset must serve: an episode needs at least `stack + 1` frames.
    pub stack: usize,
    /// Replace an existing dataset at `out`.
    pub overwrite: bool,
    pub progress: bool,
}

/// What an import wrote.
#[derive(Debug, Clone)]
pub struct ImportSummary {
    pub system: SystemSpec,
    pub dt: f64,
    /// Episodes in test, val, train.
    pub episodes: [usize; 3],
    pub frames: usize,
    pub bytes_on_disk: u64,
    pub seconds: f64,
}

/// `DIR/meta.json`: what the recording says of itself; every field optional.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct RecordingMeta {
    name: Option<String>,
    dt: Option<f64>,
    controls: Option<Vec<ControlSpec>>,
    /// Free text, kept as the dataset's `controller` (how the controls were produced).
    controller: Option<String>,
}

/// One episode as the first pass found it.
struct Episode {
    frames: Vec<PathBuf>,
    /// `(frames − 1) × n`.
    controls: Vec<f32>,
    /// `frames × s`, or empty.
    states: Vec<f64>,
}

fn input(path: &Path, reason: impl Into<String>) -> Error {
    Error::Input {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Imports `opts.from` into `opts.out` (see the module doc).
pub fn import(opts: &ImportOptions) -> Result<ImportSummary> {
    let started = std::time::Instant::now();
    opts.preprocess.validate()?;
    check_options(opts)?;
    let meta = read_meta(&opts.from)?;
    let (system, dt, episodes) = scan(opts, &meta)?;
    let assignment = assign_splits(episodes.len(), opts)?;
    let total_frames: usize = episodes.iter().map(|e| e.frames.len()).sum();
    let bar = crate::progress::bar(total_frames as u64, "frames", opts.progress);

    let staging = staging_dir(&opts.out);
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging).map_err(crate::fsio::at::<Error>(&staging))?;
    let cleanup = RemoveOnDrop(staging.clone());
    let id = dataset_id(&system, opts, &episodes);
    let mut bytes_on_disk = 0;
    let mut counts = [0; 3];
    for (k, split) in Split::ALL.into_iter().enumerate() {
        let members: Vec<&Episode> = assignment[k].iter().map(|&i| &episodes[i]).collect();
        counts[k] = members.len();
        let meta = DatasetMeta {
            format_version: FORMAT_VERSION,
            dataset_id: id.clone(),
            system: system.clone(),
            split,
            seed: opts.seed,
            preprocess: opts.preprocess,
            control_dim: system.control_dim(),
            state_dim: system.states.len(),
            episodes: members.len(),
            frames: members.iter().map(|e| e.frames.len()).sum(),
            dt,
            controller: meta
                .controller
                .clone()
                .unwrap_or_else(|| format!("recorded; imported from {}", folder_name(&opts.from))),
            holds: None,
            pairs: None,
            start: None,
        };
        bytes_on_disk += write_split(&staging, &meta, &members, &opts.preprocess, &bar)?;
    }
    bar.finish_and_clear();
    publish(&staging, &opts.out, opts.overwrite)?;
    // Nothing is left to clean up once the folder is renamed into place.
    drop(cleanup);
    Ok(ImportSummary {
        system,
        dt,
        episodes: counts,
        frames: total_frames,
        bytes_on_disk,
        seconds: started.elapsed().as_secs_f64(),
    })
}

fn check_options(opts: &ImportOptions) -> Result<()> {
    let shares_ok = |v: f64| (0.0..1.0).contains(&v);
    if !shares_ok(opts.test_share)
        || !shares_ok(opts.val_share)
        || opts.test_share + opts.val_share >= 1.0
    {
        return Err(Error::Options(format!(
            "--split {},{}: the test and validation shares must be in [0, 1) and leave episodes to train on",
            opts.test_share, opts.val_share
        )));
    }
    if opts.stack == 0 {
        return Err(Error::Options("--stack must be at least 1".into()));
    }
    if let Some(dt) = opts.dt {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(Error::Options(format!("--dt {dt} must be positive")));
        }
    }
    if opts.out.exists() && !opts.overwrite {
        let empty = std::fs::read_dir(&opts.out).is_ok_and(|mut d| d.next().is_none());
        if !empty {
            return Err(Error::Options(format!(
                "{} exists and is not empty; pass --overwrite to replace it",
                opts.out.display()
            )));
        }
    }
    Ok(())
}

fn read_meta(dir: &Path) -> Result<RecordingMeta> {
    let path = dir.join("meta.json");
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| input(&path, e.to_string())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(RecordingMeta::default()),
        Err(e) => Err(crate::fsio::at::<Error>(&path)(e)),
    }
}

fn folder_name(dir: &Path) -> String {
    let name = dir
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "recording".into());
    let clean: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "_-.".contains(c) {
                c
            } else {
                '-'
            }
        })
        .take(64)
        .collect();
    if clean.is_empty() {
        "recording".into()
    } else {
        clean
    }
}

/// The first pass: every episode read and checked; the system they describe.
fn scan(opts: &ImportOptions, meta: &RecordingMeta) -> Result<(SystemSpec, f64, Vec<Episode>)> {
    let dt = opts.dt.or(meta.dt).ok_or_else(|| {
        input(
            &opts.from.join("meta.json"),
            "no frame period: pass --dt SECONDS or put \"dt\" in meta.json",
        )
    })?;
    if !(dt.is_finite() && dt > 0.0) {
        return Err(input(
            &opts.from.join("meta.json"),
            format!("dt {dt} must be positive"),
        ));
    }
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&opts.from)
        .map_err(crate::fsio::at::<Error>(&opts.from))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    if dirs.len() < 3 {
        return Err(input(
            &opts.from,
            format!(
                "{} episode folders; an import needs at least 3 (one each for train, val and test)",
                dirs.len()
            ),
        ));
    }
    let declared = meta.controls.as_deref();
    if let Some(controls) = declared {
        // The declared controls are checked before any episode is compared with them.
        SystemSpec {
            name: "recording".into(),
            controls: controls.to_vec(),
            states: Vec::new(),
        }
        .validate()
        .map_err(|e| input(&opts.from.join("meta.json"), e))?;
    }
    let mut control_names: Option<Vec<String>> =
        declared.map(|c| c.iter().map(|c| c.name.clone()).collect());
    let mut state_names: Option<Vec<String>> = None;
    let mut episodes = Vec::with_capacity(dirs.len());
    for dir in dirs {
        let frames = frame_files(&dir)?;
        if frames.len() < opts.stack + 1 {
            return Err(input(
                &dir,
                format!(
                    "{} frames; an episode needs at least {} (the frame stack of {} and one step)",
                    frames.len(),
                    opts.stack + 1,
                    opts.stack
                ),
            ));
        }
        check_frame_sizes(&frames)?;
        let (path, names, controls) =
            read_controls(&dir, frames.len() - 1, control_names.as_deref())?;
        if let Some(spec) = declared {
            check_bounds(&path, &names, &controls, spec)?;
        }
        match &control_names {
            Some(known) if *known != names => {
                return Err(input(
                    &dir,
                    format!(
                        "control columns {} differ from the other episodes' {}",
                        names.join(","),
                        known.join(",")
                    ),
                ))
            }
            _ => control_names = Some(names),
        }
        let states_path = dir.join("states.csv");
        let states = if states_path.exists() {
            let table = read_csv(&states_path)?;
            if table.rows != frames.len() {
                return Err(input(
                    &states_path,
                    format!(
                        "{} rows, the episode has {} frames (one state row per frame)",
                        table.rows,
                        frames.len()
                    ),
                ));
            }
            match &state_names {
                Some(known) if *known != table.names => {
                    return Err(input(
                        &states_path,
                        format!(
                            "state columns {} differ from the other episodes' {}",
                            table.names.join(","),
                            known.join(",")
                        ),
                    ))
                }
                _ => state_names = Some(table.names),
            }
            table.values
        } else {
            if state_names.as_ref().is_some_and(|n| !n.is_empty()) {
                return Err(input(
                    &states_path,
                    "missing: the other episodes record states, every episode must",
                ));
            }
            state_names = Some(Vec::new());
            Vec::new()
        };
        episodes.push(Episode {
            frames,
            controls,
            states,
        });
    }
    let control_names = control_names.expect("at least one episode");
    let controls = match declared {
        Some(spec) => spec.to_vec(),
        // No declared bounds: the range the data explored, which planners then stay inside.
        None => control_names
            .iter()
            .enumerate()
            .map(|(j, name)| {
                let n = control_names.len();
                let values = episodes
                    .iter()
                    .flat_map(|e| e.controls.iter().skip(j).step_by(n));
                let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                    (lo.min(v as f64), hi.max(v as f64))
                });
                let (lo, hi) = if lo < hi {
                    (lo, hi)
                } else {
                    (lo - 1.0, hi + 1.0)
                };
                ControlSpec {
                    name: name.clone(),
                    low: lo,
                    high: hi,
                }
            })
            .collect(),
    };
    let system = SystemSpec {
        name: opts
            .name
            .clone()
            .or_else(|| meta.name.clone())
            .unwrap_or_else(|| folder_name(&opts.from)),
        controls,
        states: state_names.unwrap_or_default(),
    };
    system
        .validate()
        .map_err(|e| input(&opts.from.join("meta.json"), e))?;
    Ok((system, dt, episodes))
}

/// The episode's frame files, numbered `0, 1, …` without gaps (any zero padding).
fn frame_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut numbered = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(crate::fsio::at::<Error>(dir))? {
        let path = entry.map_err(crate::fsio::at::<Error>(dir))?.path();
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase());
        if !matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) {
            continue;
        }
        let stem = path.file_stem().unwrap_or_default().to_string_lossy();
        let index: usize = stem.parse().map_err(|_| {
            input(
                &path,
                "a frame's name must be its index, e.g. 000000.png, 000001.png, …",
            )
        })?;
        numbered.push((index, path));
    }
    numbered.sort();
    for (k, (index, path)) in numbered.iter().enumerate() {
        if *index != k {
            return Err(input(
                path,
                format!("frame {k} is missing (frames are numbered 0, 1, … without gaps)"),
            ));
        }
    }
    if numbered.is_empty() {
        return Err(input(dir, "no frames (000000.png, … or .jpg)"));
    }
    Ok(numbered.into_iter().map(|(_, p)| p).collect())
}

/// Reads only the image headers: every frame of an episode has the first one's size.
fn check_frame_sizes(frames: &[PathBuf]) -> Result<()> {
    let size = |p: &Path| {
        image::ImageReader::open(p)
            .map_err(crate::fsio::at::<Error>(p))?
            .with_guessed_format()
            .map_err(crate::fsio::at::<Error>(p))?
            .into_dimensions()
            .map_err(|e| input(p, format!("unreadable image: {e}")))
    };
    let sizes: Vec<(u32, u32)> = frames.par_iter().map(|p| size(p)).collect::<Result<_>>()?;
    if let Some(k) = sizes.iter().position(|s| *s != sizes[0]) {
        return Err(input(
            &frames[k],
            format!(
                "frame {k} is {}x{}, the episode's first frame {}x{} (one size per episode)",
                sizes[k].0, sizes[k].1, sizes[0].0, sizes[0].1
            ),
        ));
    }
    Ok(())
}

/// A table with named columns.
struct Table {
    names: Vec<String>,
    rows: usize,
    /// Row-major.
    values: Vec<f64>,
}

/// The episode's controls: `controls.csv` or `controls.npy` (columns named by `names`, else
/// `u0, u1, …`), exactly `rows` finite rows.
fn read_controls(
    dir: &Path,
    rows: usize,
    names: Option<&[String]>,
) -> Result<(PathBuf, Vec<String>, Vec<f32>)> {
    let (csv, npy) = (dir.join("controls.csv"), dir.join("controls.npy"));
    let (path, table) = match (csv.exists(), npy.exists()) {
        (true, true) => return Err(input(dir, "both controls.csv and controls.npy; keep one")),
        (true, false) => {
            let t = read_csv(&csv)?;
            (csv, t)
        }
        (false, true) => {
            let t = read_npy(&npy, names)?;
            (npy, t)
        }
        (false, false) => return Err(input(&csv, "missing (or controls.npy)")),
    };
    if table.rows != rows {
        return Err(input(
            &path,
            format!(
                "{} rows, the episode's {} frames need {rows} (one control row per transition)",
                table.rows,
                rows + 1
            ),
        ));
    }
    if table.names.is_empty() {
        return Err(input(&path, "no control columns"));
    }
    let values = table.values.iter().map(|&v| v as f32).collect();
    Ok((path, table.names, values))
}

fn check_bounds(
    path: &Path,
    names: &[String],
    controls: &[f32],
    spec: &[ControlSpec],
) -> Result<()> {
    let declared: Vec<&str> = spec.iter().map(|c| c.name.as_str()).collect();
    if names
        .iter()
        .map(String::as_str)
        .ne(declared.iter().copied())
    {
        return Err(input(
            path,
            format!(
                "columns {} are not meta.json's controls {}",
                names.join(","),
                declared.join(",")
            ),
        ));
    }
    let n = names.len();
    for (i, &v) in controls.iter().enumerate() {
        let c = &spec[i % n];
        if (v as f64) < c.low || (v as f64) > c.high {
            return Err(input(
                path,
                format!(
                    "row {} (line {}): {} = {v} is outside meta.json's bounds [{}, {}]",
                    i / n,
                    i / n + 2,
                    c.name,
                    c.low,
                    c.high
                ),
            ));
        }
    }
    Ok(())
}

/// A CSV of numbers with a header row of names; every cell finite.
fn read_csv(path: &Path) -> Result<Table> {
    let text = std::fs::read_to_string(path).map_err(crate::fsio::at::<Error>(path))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines
        .next()
        .ok_or_else(|| input(path, "empty: expected a header row naming the columns"))?;
    let names: Vec<String> = header.split(',').map(|s| s.trim().to_string()).collect();
    if let Some(bad) = names
        .iter()
        .find(|n| n.parse::<f64>().is_ok() || n.is_empty())
    {
        return Err(input(
            path,
            format!("line 1: '{bad}' is not a column name (the first row must name the columns)"),
        ));
    }
    let mut values = Vec::new();
    let mut rows = 0;
    for (line_no, line) in lines {
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() != names.len() {
            return Err(input(
                path,
                format!(
                    "row {rows} (line {}): {} values, the header names {}",
                    line_no + 1,
                    cells.len(),
                    names.len()
                ),
            ));
        }
        for (cell, name) in cells.iter().zip(&names) {
            let v: f64 = cell.trim().parse().map_err(|_| {
                input(
                    path,
                    format!(
                        "row {rows} (line {}): {name} = '{}' is not a number",
                        line_no + 1,
                        cell.trim()
                    ),
                )
            })?;
            if !v.is_finite() {
                return Err(input(
                    path,
                    format!(
                        "row {rows} (line {}): {name} = {v} is not finite",
                        line_no + 1
                    ),
                ));
            }
            values.push(v);
        }
        rows += 1;
    }
    Ok(Table {
        names,
        rows,
        values,
    })
}

/// A numpy `.npy` file of f32 or f64, shape `(rows,)` or `(rows, n)`, C order; every value finite.
fn read_npy(path: &Path, names: Option<&[String]>) -> Result<Table> {
    let bytes = std::fs::read(path).map_err(crate::fsio::at::<Error>(path))?;
    let bad = |reason: String| input(path, reason);
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("not a .npy file (no \\x93NUMPY magic)".into()));
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize,
            12,
        ),
        v => return Err(bad(format!(".npy version {v} is not supported"))),
    };
    let header = bytes
        .get(start..start + header_len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| bad("truncated .npy header".into()))?;
    let field = |key: &str| {
        let at = header
            .find(&format!("'{key}'"))
            .ok_or_else(|| bad(format!(".npy header has no '{key}'")))?;
        Ok::<_, Error>(header[at + key.len() + 2..].trim_start_matches([':', ' ']))
    };
    let descr = field("descr")?;
    let width = if descr.starts_with("'<f4'") {
        4
    } else if descr.starts_with("'<f8'") {
        8
    } else {
        return Err(bad(format!(
            "dtype {} is not supported (little-endian float32 or float64)",
            descr.split(',').next().unwrap_or("")
        )));
    };
    if field("fortran_order")?.starts_with("True") {
        return Err(bad(
            "Fortran-ordered arrays are not supported (save with C order)".into(),
        ));
    }
    let shape_text = field("shape")?;
    let shape_text = &shape_text[1..shape_text
        .find(')')
        .ok_or_else(|| bad("bad shape".into()))?];
    let shape: Vec<usize> = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse()
                .map_err(|_| bad(format!("bad shape ({shape_text})")))
        })
        .collect::<Result<_>>()?;
    let (rows, cols) = match shape[..] {
        [r] => (r, 1),
        [r, c] => (r, c),
        _ => {
            return Err(bad(format!(
                "shape ({shape_text}): expected (rows,) or (rows, n)"
            )))
        }
    };
    let data = &bytes[start + header_len..];
    if data.len() != rows * cols * width {
        return Err(bad(format!(
            "{} data bytes, shape ({shape_text}) needs {}",
            data.len(),
            rows * cols * width
        )));
    }
    let values: Vec<f64> = if width == 4 {
        data.chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")) as f64)
            .collect()
    } else {
        data.chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect()
    };
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(bad(format!(
            "row {}, column {}: {} is not finite",
            i / cols,
            i % cols,
            values[i]
        )));
    }
    let names = match names {
        Some(n) if n.len() == cols => n.to_vec(),
        Some(n) => {
            return Err(bad(format!(
                "{cols} columns, meta.json names {} controls",
                n.len()
            )))
        }
        None => (0..cols).map(|j| format!("u{j}")).collect(),
    };
    Ok(Table {
        names,
        rows,
        values,
    })
}

/// Test, val and train episode indices: a seeded shuffle, then the shares (at least one each).
fn assign_splits(episodes: usize, opts: &ImportOptions) -> Result<[Vec<usize>; 3]> {
    let mut order: Vec<usize> = (0..episodes).collect();
    order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(opts.seed));
    let count = |share: f64| ((share * episodes as f64).round() as usize).max(1);
    let (test, val) = (count(opts.test_share), count(opts.val_share));
    if test + val >= episodes {
        return Err(Error::Options(format!(
            "{episodes} episodes leave none to train on after {test} test and {val} validation episodes"
        )));
    }
    let mut test_set = order[..test].to_vec();
    let mut val_set = order[test..test + val].to_vec();
    let mut train_set = order[test + val..].to_vec();
    // Episodes keep their recorded order inside a split.
    test_set.sort_unstable();
    val_set.sort_unstable();
    train_set.sort_unstable();
    Ok([test_set, val_set, train_set])
}

/// Names the import: system, seed, episodes, frame size and a digest of the controls, so that two
/// different recordings never share an id.
fn dataset_id(system: &SystemSpec, opts: &ImportOptions, episodes: &[Episode]) -> String {
    // FNV-1a over the frame counts and the controls' bits.
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    let mut feed = |v: u64| {
        for b in v.to_le_bytes() {
            hash = (hash ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for e in episodes {
        feed(e.frames.len() as u64);
        e.controls.iter().for_each(|u| feed(u.to_bits() as u64));
    }
    let p = &opts.preprocess;
    format!(
        "{}-import-s{}-e{}-{}x{}-{:08x}",
        system.name,
        opts.seed,
        episodes.len(),
        p.height,
        p.width,
        hash >> 32
    )
}

/// Decodes one frame file and preprocesses it.
fn load_frame(path: &Path, preprocess: &Preprocess) -> Result<Vec<u8>> {
    let image = image::ImageReader::open(path)
        .map_err(crate::fsio::at::<Error>(path))?
        .with_guessed_format()
        .map_err(crate::fsio::at::<Error>(path))?
        .decode()
        .map_err(|e| input(path, format!("unreadable image: {e}")))?;
    let rgb = match image {
        image::DynamicImage::ImageRgb8(rgb) => rgb,
        other => other.to_rgb8(),
    };
    Ok(preprocess.apply(&rgb))
}

/// Streams one split into `dir`: the header and the small arrays first (known from the scan), then
/// the frames episode by episode. Returns the bytes written.
fn write_split(
    dir: &Path,
    meta: &DatasetMeta,
    episodes: &[&Episode],
    preprocess: &Preprocess,
    bar: &indicatif::ProgressBar,
) -> Result<u64> {
    let (h, w) = (preprocess.height, preprocess.width);
    let frames: usize = episodes.iter().map(|e| e.frames.len()).sum();
    let (n, s) = (meta.control_dim, meta.state_dim);
    let states: Vec<u8> = episodes
        .iter()
        .flat_map(|e| e.states.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    let mut offsets = vec![0i64];
    for e in episodes {
        offsets.push(offsets.last().expect("non-empty") + e.frames.len() as i64);
    }
    let offsets: Vec<u8> = offsets.iter().flat_map(|v| v.to_le_bytes()).collect();
    let controls: Vec<u8> = episodes
        .iter()
        .flat_map(|e| e.controls.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    // Tensors in safetensors' own order (by descending dtype size), frames last.
    let sections: [(&str, &str, Vec<usize>, usize); 4] = [
        ("states", "F64", vec![frames, s], states.len()),
        (
            "episode_offsets",
            "I64",
            vec![episodes.len() + 1],
            offsets.len(),
        ),
        (
            "controls",
            "F32",
            vec![frames - episodes.len(), n],
            controls.len(),
        ),
        ("frames", "U8", vec![frames, h, w], frames * h * w),
    ];
    let mut header = serde_json::Map::new();
    let mut at = 0;
    for (name, dtype, shape, len) in &sections {
        header.insert(
            name.to_string(),
            serde_json::json!({ "dtype": dtype, "shape": shape, "data_offsets": [at, at + len] }),
        );
        at += len;
    }
    let metadata = crate::tensorfile::metadata(
        FORMAT_NAME,
        &serde_json::to_value(meta).expect("meta serialises"),
    );
    header.insert("__metadata__".into(), serde_json::json!(metadata));
    let mut header = serde_json::to_vec(&header).expect("header serialises");
    header.resize(header.len().next_multiple_of(8), b' ');

    let path = meta.split.file_in(dir);
    let io = crate::fsio::at::<Error>(&path);
    let file = std::fs::File::create(&path).map_err(crate::fsio::at::<Error>(&path))?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    let write = |out: &mut std::io::BufWriter<std::fs::File>, bytes: &[u8]| {
        out.write_all(bytes)
            .map_err(|e| crate::fsio::at::<Error>(&path)(e))
    };
    write(&mut out, &(header.len() as u64).to_le_bytes())?;
    write(&mut out, &header)?;
    write(&mut out, &states)?;
    write(&mut out, &offsets)?;
    write(&mut out, &controls)?;
    for e in episodes {
        let planes: Vec<Vec<u8>> = e
            .frames
            .par_iter()
            .map(|f| {
                let plane = load_frame(f, preprocess);
                bar.inc(1);
                plane
            })
            .collect::<Result<_>>()?;
        for plane in &planes {
            write(&mut out, plane)?;
        }
    }
    let file = out
        .into_inner()
        .map_err(|e| crate::fsio::at::<Error>(&path)(e.into_error()))?;
    file.sync_all().map_err(io)?;
    Ok(8 + header.len() as u64 + at as u64)
}

/// `OUT`'s staging folder: hidden, beside it, unique per process.
fn staging_dir(out: &Path) -> PathBuf {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    out.with_file_name(format!(".{name}.import.{}", std::process::id()))
}

/// Moves the finished staging folder to `out` (replacing an old one when allowed).
fn publish(staging: &Path, out: &Path, overwrite: bool) -> Result<()> {
    let old = out.with_file_name(format!(
        ".{}.old.{}",
        out.file_name().unwrap_or_default().to_string_lossy(),
        std::process::id()
    ));
    let had_old = out.exists();
    if had_old {
        if !overwrite && std::fs::read_dir(out).is_ok_and(|mut d| d.next().is_some()) {
            return Err(Error::Options(format!(
                "{} appeared during the import; pass --overwrite to replace it",
                out.display()
            )));
        }
        std::fs::rename(out, &old).map_err(crate::fsio::at::<Error>(out))?;
    }
    if let Err(e) = std::fs::rename(staging, out) {
        if had_old {
            let _ = std::fs::rename(&old, out);
        }
        return Err(crate::fsio::at::<Error>(out)(e));
    }
    if had_old {
        let _ = std::fs::remove_dir_all(&old);
    }
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Removes a folder when dropped (the staging folder of an import that failed).
struct RemoveOnDrop(PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
