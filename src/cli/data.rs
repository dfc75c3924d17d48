//! `cknet collect` and `cknet env`.

use anyhow::{Context, Result};
use cknet::data::{self, CollectOptions, Split};
use cknet::env::{CropBand, EnvKind, Preprocess, StartSpec};
use clap::{Args, Subcommand};
use std::io::BufRead;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct CollectArgs {
    #[arg(long, value_parser = super::values::parser::<EnvKind>())]
    pub env: EnvKind,
    /// Output folder (created); gets train/val/test.safetensors.
    #[arg(long)]
    pub out: PathBuf,
    /// Total episodes, split in Table I's proportions [default: 250 for cartpole, 240 for mountaincar].
    #[arg(long)]
    pub episodes: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episode length range in steps, e.g. 200..300 [default: Table I's range for the env].
    #[arg(long, value_parser = parse_range)]
    pub steps: Option<(usize, usize)>,
    #[command(flatten)]
    pub preprocess: PreprocessArgs,
    /// Share of steps in which the control is held at +1 or -1 instead of the controller's action,
    /// e.g. 0.3: makes the control's effect visible to training (recorded in the dataset metadata).
    #[arg(long)]
    pub hold_share: Option<f64>,
    /// Length range of a held segment in steps [default: 30..60 mountaincar, 4..10 cartpole].
    #[arg(long, value_parser = parse_range, requires = "hold_share")]
    pub hold_steps: Option<(usize, usize)>,
    /// Also append this many paired branches to the train split: two episodes from one simulator
    /// state, one pushed at +1 and the other at -1 for the same number of steps, then the same
    /// controller. Their difference is the control's effect alone (`cknet train --pair-weight`).
    #[arg(long)]
    pub pairs: Option<usize>,
    /// Steps of each branch after the branch point [default: 60 mountaincar, 30 cartpole].
    #[arg(long, requires = "pairs")]
    pub pair_steps: Option<usize>,
    /// Length range of the opposite pushes, e.g. 30..60 [default: 30..60 mountaincar, 4..10 cartpole].
    #[arg(long, value_parser = parse_range, requires = "pairs")]
    pub pair_hold: Option<(usize, usize)>,
    /// Start the episodes elsewhere than the reset distribution: components by name, `lo:hi` or
    /// `a|b|…` (as `cknet control --start`), e.g. CartPole's hard starts
    /// `theta=0.15|-0.15,theta_dot=-0.3:0.3,x_dot=-0.3:0.3,x=-0.5:0.5` (recorded in the metadata).
    #[arg(long, value_parser = |s: &str| s.parse::<StartSpec>())]
    pub start: Option<StartSpec>,
    /// Also write a contact sheet of frames from a few training episodes.
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Args)]
#[command(
    after_help = "Layout of --from (docs/FORMAT.md, \"Import layout\"):\n  \
DIR/meta.json                optional: {\"name\": ..., \"dt\": 0.05, \"controls\": [{\"name\": \"torque\", \"low\": -2, \"high\": 2}]}\n  \
DIR/EPISODE/000000.png ...   frames (PNG or JPEG, RGB or gray, one size per episode)\n  \
DIR/EPISODE/controls.csv     one row per transition (frames - 1 rows), a header naming the columns (or controls.npy)\n  \
DIR/EPISODE/states.csv       optional: one row per frame, named columns (for read-outs and evaluation)\n\n\
Nothing is written unless every episode is valid: an error names the file and the row or frame."
)]
pub struct ImportArgs {
    /// Folder of recorded episodes, one subfolder each (`python -m cknet.record` writes one).
    #[arg(long)]
    pub from: PathBuf,
    /// Dataset folder to write (train/val/test.safetensors); must be new or empty.
    #[arg(long)]
    pub out: PathBuf,
    /// Crop band as fractions top,bottom,left,right of each frame [default: the whole frame].
    #[arg(long, value_parser = parse_crop)]
    pub crop: Option<CropBand>,
    /// Model input size HxW in pixels, area-resized from the crop.
    #[arg(long, value_parser = parse_size, default_value = "64x64")]
    pub size: (usize, usize),
    /// Plain grayscale (luma), no brightening; the default.
    #[arg(long, conflicts_with = "threshold")]
    pub gray: bool,
    /// Brighten: grayscale values above X (in [0, 1]) become white, as the built-in simulators'
    /// 0.8 removes light backgrounds and shading.
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Shares of the episodes held out for test and validation, e.g. 0.1,0.1 (at least one each).
    #[arg(long, value_delimiter = ',', default_values_t = [0.1, 0.1])]
    pub split: Vec<f64>,
    /// Seeds the (deterministic) assignment of episodes to splits.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frame period in seconds [default: meta.json's dt].
    #[arg(long)]
    pub dt: Option<f64>,
    /// The system's name, shown by the daemon [default: meta.json's name, else the folder's].
    #[arg(long)]
    pub name: Option<String>,
    /// The frame stack the model will use: shorter episodes are refused.
    #[arg(long, default_value_t = 2)]
    pub stack: usize,
    /// Replace --out if it holds a dataset.
    #[arg(long)]
    pub overwrite: bool,
    /// Also write a contact sheet of preprocessed frames from a few training episodes.
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// Overrides of an environment's default preprocessing.
#[derive(Debug, Args, Clone)]
pub struct PreprocessArgs {
    /// Model input height in pixels [default: 40 cartpole, 64 mountaincar].
    #[arg(long)]
    pub height: Option<usize>,
    /// Model input width in pixels [default: 120 cartpole, 64 mountaincar].
    #[arg(long)]
    pub width: Option<usize>,
    /// Crop band as fractions top,bottom,left,right of the raw frame.
    #[arg(long, value_parser = parse_crop)]
    pub crop: Option<CropBand>,
}

impl PreprocessArgs {
    pub fn resolve(&self, env: EnvKind) -> Result<Preprocess> {
        let mut p = env.default_preprocess();
        p.height = self.height.unwrap_or(p.height);
        p.width = self.width.unwrap_or(p.width);
        p.crop = self.crop.unwrap_or(p.crop);
        p.validate()?;
        Ok(p)
    }
}

#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// Integrate from a state under a control sequence; prints one JSON object per step.
    Rollout {
        #[arg(long, value_parser = super::values::parser::<EnvKind>())]
        env: EnvKind,
        /// Start state, comma separated (cartpole: x,x_dot,theta,theta_dot; mountaincar: position,velocity).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        state: Vec<f64>,
        /// File with one control per line, or - for stdin.
        #[arg(long)]
        actions: PathBuf,
        /// Stop after the first step that terminates.
        #[arg(long)]
        stop_on_terminate: bool,
    },
    /// Render a state to PNG: the raw 600x400 frame, or the model input with --preprocessed.
    Render {
        #[arg(long, value_parser = super::values::parser::<EnvKind>())]
        env: EnvKind,
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        state: Vec<f64>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        preprocessed: bool,
        #[command(flatten)]
        preprocess: PreprocessArgs,
    },
}

fn parse_range(s: &str) -> std::result::Result<(usize, usize), String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("expected MIN..MAX, got '{s}'"))?;
    let a = a.trim().parse().map_err(|e| format!("{a}: {e}"))?;
    let b = b
        .trim()
        .trim_start_matches('=')
        .parse()
        .map_err(|e| format!("{b}: {e}"))?;
    Ok((a, b))
}

fn parse_size(s: &str) -> std::result::Result<(usize, usize), String> {
    let (h, w) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected HxW, e.g. 64x64, got '{s}'"))?;
    let h = h.trim().parse().map_err(|e| format!("{h}: {e}"))?;
    let w = w.trim().parse().map_err(|e| format!("{w}: {e}"))?;
    Ok((h, w))
}

fn parse_crop(s: &str) -> std::result::Result<CropBand, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x}: {e}")))
        .collect::<std::result::Result<_, _>>()?;
    match v[..] {
        [top, bottom, left, right] => Ok(CropBand {
            top,
            bottom,
            left,
            right,
        }),
        _ => Err(format!(
            "expected 4 fractions top,bottom,left,right, got {}",
            v.len()
        )),
    }
}

pub fn collect(args: CollectArgs) -> Result<()> {
    let opts = CollectOptions {
        env: args.env,
        out: args.out.clone(),
        episodes: args.episodes,
        seed: args.seed,
        preprocess: args.preprocess.resolve(args.env)?,
        steps: args.steps,
        holds: args.hold_share.map(|share| {
            let mut h = data::collect::HoldSegments::default_for(args.env, share);
            if let Some((lo, hi)) = args.hold_steps {
                (h.min_steps, h.max_steps) = (lo, hi);
            }
            h
        }),
        pairs: args.pairs.map(|count| {
            let mut p = data::collect::PairBranches::default_for(args.env, count);
            p.steps = args.pair_steps.unwrap_or(p.steps);
            if let Some((lo, hi)) = args.pair_hold {
                (p.min_hold, p.max_hold) = (lo, hi);
            }
            p
        }),
        start: args.start.clone(),
        progress: !args.quiet,
    };
    let s = data::collect(&opts)?;
    println!(
        "{}: {} episodes (test {}, val {}, train {}{}), {} frames in {:.1} s ({:.0} frames/s), {:.1} MB on disk; {} episodes {}",
        args.out.display(),
        s.episodes.iter().sum::<usize>(),
        s.episodes[0],
        s.episodes[1],
        s.episodes[2],
        match s.pairs {
            0 => String::new(),
            n => format!(" and {n} paired branches"),
        },
        s.frames,
        s.seconds,
        s.frames as f64 / s.seconds,
        s.bytes_on_disk as f64 / 1e6,
        s.notable_episodes,
        s.notable_label
    );
    if let Some(path) = args.preview {
        let train = data::Dataset::open_split(&args.out, Split::Train)?;
        data::collect::preview(&train, 6, 10, &path)?;
        println!("preview: {}", path.display());
    }
    Ok(())
}

pub fn import(args: ImportArgs) -> Result<()> {
    let [_, _] = args.split[..] else {
        anyhow::bail!(
            "--split takes two shares, test and validation, e.g. 0.1,0.1; got {:?}",
            args.split
        );
    };
    let split = &args.split;
    let (height, width) = args.size;
    let preprocess = Preprocess {
        threshold: args.threshold.unwrap_or(1.0),
        crop: args.crop.unwrap_or(CropBand {
            top: 0.0,
            bottom: 1.0,
            left: 0.0,
            right: 1.0,
        }),
        height,
        width,
    };
    let opts = data::ImportOptions {
        from: args.from.clone(),
        out: args.out.clone(),
        preprocess,
        test_share: split[0],
        val_share: split[1],
        seed: args.seed,
        dt: args.dt,
        name: args.name.clone(),
        stack: args.stack,
        overwrite: args.overwrite,
        progress: !args.quiet,
    };
    let s = data::import(&opts)?;
    let controls: Vec<String> = s
        .system
        .controls
        .iter()
        .map(|c| format!("{} in [{}, {}]", c.name, c.low, c.high))
        .collect();
    println!(
        "{}: system {} ({}; states: {}), dt {} s; {} episodes (test {}, val {}, train {}), {} frames of {height}x{width} in {:.1} s ({:.0} frames/s), {:.1} MB on disk",
        args.out.display(),
        s.system.name,
        controls.join(", "),
        if s.system.states.is_empty() { "none".to_string() } else { s.system.states.join(", ") },
        s.dt,
        s.episodes.iter().sum::<usize>(),
        s.episodes[0],
        s.episodes[1],
        s.episodes[2],
        s.frames,
        s.seconds,
        s.frames as f64 / s.seconds,
        s.bytes_on_disk as f64 / 1e6,
    );
    if let Some(path) = args.preview {
        let train = data::Dataset::open_split(&args.out, Split::Train)?;
        data::collect::preview(&train, 6, 10, &path)?;
        println!("preview: {}", path.display());
    }
    Ok(())
}

pub fn env(cmd: EnvCommand) -> Result<()> {
    match cmd {
        EnvCommand::Rollout {
            env,
            state,
            actions,
            stop_on_terminate,
        } => {
            let mut sim = env.simulator(&state)?;
            let reader: Box<dyn BufRead> = if actions.as_os_str() == "-" {
                Box::new(std::io::stdin().lock())
            } else {
                Box::new(std::io::BufReader::new(
                    std::fs::File::open(&actions)
                        .with_context(|| format!("opening actions file {}", actions.display()))?,
                ))
            };
            let mut out = std::io::BufWriter::new(std::io::stdout().lock());
            let mut step = 0;
            for (line_no, line) in reader.lines().enumerate() {
                let line = line?;
                let text = line.trim();
                if text.is_empty() || text.starts_with('#') {
                    continue;
                }
                let u: f64 = text.parse().with_context(|| {
                    format!("actions line {}: '{text}' is not a number", line_no + 1)
                })?;
                if !u.is_finite() {
                    Err(cknet::env::Error::NonFiniteControl { step, value: u })?;
                }
                let outcome = sim.step(u);
                step += 1;
                let record = serde_json::json!({
                    "step": step,
                    "state": sim.state(),
                    "reward": outcome.reward,
                    "terminated": outcome.terminated,
                });
                use std::io::Write;
                writeln!(out, "{record}")?;
                if outcome.terminated && stop_on_terminate {
                    break;
                }
            }
            Ok(())
        }
        EnvCommand::Render {
            env,
            state,
            out,
            preprocessed,
            preprocess,
        } => {
            let sim = env.simulator(&state)?;
            let frame = sim.render();
            let img = if preprocessed {
                let p = preprocess.resolve(env)?;
                image::DynamicImage::ImageLuma8(
                    image::GrayImage::from_raw(p.width as u32, p.height as u32, p.apply(&frame))
                        .expect("size matches"),
                )
            } else {
                image::DynamicImage::ImageRgb8(frame)
            };
            cknet::imageio::save_png_atomic(&img, &out)
                .with_context(|| format!("writing {}", out.display()))?;
            Ok(())
        }
    }
}
