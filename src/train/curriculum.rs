//! A window curriculum as one command (`cknet train --curriculum 10,20,40,120`): stages that train
//! the same model on longer and longer windows, each a run of its own in `OUT/stage<i>-p<w>/` that
//! starts from the previous stage's weights. A stage ends at `--steps` or when the plateau rule says
//! it has converged; an interrupted curriculum resumes (`--resume`) in the stage it stopped in.

use super::{train, Error, Result, TrainOptions, TrainSummary, CHECKPOINT_FILE, CURVES_FILE};
use crate::checkpoint::Checkpoint;
use crate::config::Config;
use candle_core::Device;
use std::path::{Path, PathBuf};

/// The curriculum's windows and the first stage's config, written when it starts: a resume checks it
/// continues the same curriculum and builds the stages not yet begun from the same config.
pub const CURRICULUM_FILE: &str = "curriculum.json";

#[derive(Debug, Clone)]
pub struct StageSummary {
    pub window: usize,
    pub dir: PathBuf,
    pub run: TrainSummary,
}

#[derive(Debug, Clone)]
pub struct CurriculumSummary {
    /// The stages run or found finished, in order; the last one's checkpoint is the model.
    pub stages: Vec<StageSummary>,
    pub interrupted: bool,
}

impl CurriculumSummary {
    pub fn checkpoint(&self) -> Option<&Path> {
        self.stages.last().map(|s| s.run.checkpoint.as_path())
    }
}

/// The folder of stage `i` (from 0) of window `w`.
pub fn stage_dir(out: &Path, i: usize, w: usize) -> PathBuf {
    out.join(format!("stage{}-p{w}", i + 1))
}

/// The config of a stage with window `w`: p_l = p_p = w, and a batch that keeps the first stage's
/// frames per step (`batch · w₁ / w`, at least 1), so that a 120-step stage does not cost twelve
/// times a 10-step one.
pub fn stage_config(base: &Config, first_window: usize, w: usize) -> Config {
    let mut c = base.clone();
    c.train.linear_steps = w;
    c.train.pred_steps = w;
    let scaled = (base.train.batch_size * first_window) as f64 / w as f64;
    c.train.batch_size = (scaled.round() as usize).max(1);
    c
}

/// Runs the stages of `windows` in `opts.out` (`opts.resume` continues an existing curriculum).
/// `opts.config` is the first stage's base; `opts.init_from`, if any, seeds the first stage.
pub fn train_curriculum(opts: TrainOptions, windows: &[usize]) -> Result<CurriculumSummary> {
    if windows.is_empty() || windows.contains(&0) {
        return Err(Error::Config(
            "--curriculum needs window lengths of at least 1 step, e.g. 10,20,40,120".into(),
        ));
    }
    let base = recorded_base(&opts, windows)?;
    let mut stages = Vec::new();
    let mut previous: Option<PathBuf> = opts.init_from.clone();
    for (i, &w) in windows.iter().enumerate() {
        let dir = stage_dir(&opts.out, i, w);
        let ckpt_path = dir.join(CHECKPOINT_FILE);
        let started = ckpt_path.exists();
        let config = if started {
            Checkpoint::load(&ckpt_path, &Device::Cpu)?.config
        } else {
            stage_config(&base, windows[0], w)
        };
        let stage_opts = TrainOptions {
            config,
            data: opts.data.clone(),
            out: dir.clone(),
            resume: started,
            schedule: opts.schedule.clone(),
            progress: opts.progress,
            stop: opts.stop.clone(),
            max_steps_this_run: opts.max_steps_this_run,
            init_from: if started { None } else { previous.clone() },
        };
        let run = train(stage_opts)?;
        let interrupted = run.interrupted;
        previous = Some(run.checkpoint.clone());
        stages.push(StageSummary {
            window: w,
            dir,
            run,
        });
        if interrupted || opts.stop.load(std::sync::atomic::Ordering::SeqCst) {
            draw_curves(&opts.out, &stages);
            return Ok(CurriculumSummary {
                stages,
                interrupted: true,
            });
        }
    }
    draw_curves(&opts.out, &stages);
    Ok(CurriculumSummary {
        stages,
        interrupted: false,
    })
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Listing {
    windows: Vec<usize>,
    base: Config,
}

/// The first stage's config: `opts.config`, recorded with the windows in a new curriculum, read
/// back on `--resume` (refused if the windows differ).
fn recorded_base(opts: &TrainOptions, windows: &[usize]) -> Result<Config> {
    let path = opts.out.join(CURRICULUM_FILE);
    match std::fs::read_to_string(&path) {
        Ok(_) if !opts.resume => Err(Error::RunExists {
            out: opts.out.clone(),
        }),
        Ok(text) => {
            let found: Listing = serde_json::from_str(&text)
                .map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
            if found.windows != windows {
                return Err(Error::Config(format!(
                    "{}: this folder holds the curriculum {:?}, not {windows:?}",
                    path.display(),
                    found.windows
                )));
            }
            Ok(found.base)
        }
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(super::io_err(&path)(e)),
        Err(_) if opts.resume => Err(Error::Config(format!(
            "{}: no curriculum to resume here; start without --resume",
            path.display()
        ))),
        Err(_) => {
            let listing = Listing {
                windows: windows.to_vec(),
                base: opts.config.clone(),
            };
            std::fs::create_dir_all(&opts.out).map_err(super::io_err(&opts.out))?;
            let text = serde_json::to_string_pretty(&listing).expect("serialisable");
            crate::fsio::atomic_write(&path, text.as_bytes()).map_err(super::io_err(&path))?;
            Ok(listing.base)
        }
    }
}

/// Every stage's curves one after the other in `OUT/curves.png`; a picture is not worth failing for.
fn draw_curves(out: &Path, stages: &[StageSummary]) {
    let runs: Vec<(String, Vec<super::StepMetrics>)> = stages
        .iter()
        .filter_map(|s| {
            let rows = super::curves::read_metrics(&s.dir).ok()?;
            Some((format!("p{}", s.window), rows))
        })
        .collect();
    let borrowed: Vec<(&str, &[super::StepMetrics])> = runs
        .iter()
        .map(|(name, rows)| (name.as_str(), rows.as_slice()))
        .collect();
    let path = out.join(CURVES_FILE);
    if let Err(error) = super::curves::draw(&path, &borrowed) {
        tracing::warn!(path = %path.display(), %error, "could not draw the curriculum's curves");
    }
}
