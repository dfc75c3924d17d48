//! Wire ↔ model conversions with validation: every malformed field becomes `INVALID_ARGUMENT` naming it.

use super::engine::Lane;
use super::error::{Result, ServeError};
use super::images::{self, DecodeLimits, MAX_IMAGE_SIDE};
use super::Limits;
use crate::env::Preprocess;
use crate::wire::{dense, pb, tensor_owned};
use bytes::Bytes;

/// The model's input geometry.
#[derive(Debug, Clone, Copy)]
pub struct InputGeometry {
    pub stack: usize,
    pub height: usize,
    pub width: usize,
}

/// Everything validation needs to know about the served model.
#[derive(Debug, Clone)]
pub struct ModelShape {
    pub input: InputGeometry,
    pub latent: usize,
    pub controls: usize,
    pub out_channels: usize,
    pub preprocess: Option<Preprocess>,
}

impl ModelShape {
    pub fn of(config: &crate::config::Config) -> Self {
        let m = &config.model;
        Self {
            input: InputGeometry {
                stack: m.stack,
                height: m.height,
                width: m.width,
            },
            latent: m.latent,
            controls: m.controls,
            out_channels: m.out_channels,
            preprocess: m.preprocess,
        }
    }

    fn frame_values(&self) -> usize {
        self.out_channels * self.input.height * self.input.width
    }
}

/// Validated input states, `count` of them. Tensors arrive as values; images are only checked for
/// count here and are decoded and preprocessed by [`States::resolve`], on a compute thread.
#[derive(Debug, Clone)]
pub struct States {
    pub count: usize,
    source: StatesSource,
}

#[derive(Debug, Clone)]
enum StatesSource {
    Values(Vec<f32>),
    Images {
        field: String,
        images: Vec<Bytes>,
        preprocess: Preprocess,
    },
    /// Raw RGB frames `[count, h, w, 3]` as sent.
    Rgb {
        data: Bytes,
        count: usize,
        height: usize,
        width: usize,
        preprocess: Preprocess,
    },
}

impl States {
    /// The pool lane its work belongs in: PNG/JPEG decoding is the slow kind.
    pub fn lane(&self) -> Lane {
        match self.source {
            StatesSource::Images { .. } => Lane::Images,
            StatesSource::Values(_) | StatesSource::Rgb { .. } => Lane::Fast,
        }
    }

    /// The `[N, c, H, W]` values in [0, 1]. Decodes and preprocesses images (CPU work: call it on a
    /// compute thread) within `limits`; `stop` is asked between images.
    pub fn resolve(self, limits: &DecodeLimits, stop: &dyn Fn() -> bool) -> Result<Vec<f32>> {
        match self.source {
            StatesSource::Values(v) => Ok(v),
            StatesSource::Images {
                field,
                images,
                preprocess,
            } => {
                let headers = image_headers(&images, &field, limits)?;
                preprocess_all(&preprocess, images.len(), stop, |i| {
                    // Held until the frame is preprocessed: the decoded image lives that long.
                    let held = limits
                        .budget
                        .try_reserve(headers[i].decoded_bytes)
                        .ok_or_else(|| {
                            ServeError::busy(
                                format!(
                                    "other calls hold the daemon's decoded-image budget ({} MiB); retry",
                                    limits.budget.capacity() >> 20
                                ),
                                std::time::Duration::from_millis(100),
                            )
                        })?;
                    let rgb = images::decode(&images[i])
                        .map_err(|reason| ServeError::invalid(format!("{field}[{i}]"), reason))?;
                    Ok((rgb, Some(held)))
                })
            }
            StatesSource::Rgb {
                data,
                count,
                height,
                width,
                preprocess,
            } => {
                let per_frame = height * width * 3;
                preprocess_all(&preprocess, count, stop, |i| {
                    let frame = data[i * per_frame..(i + 1) * per_frame].to_vec();
                    let rgb = image::RgbImage::from_raw(width as u32, height as u32, frame)
                        .expect("sizes checked when the command was built");
                    // Already in the message: nothing to hold from the budget.
                    Ok((rgb, None))
                })
            }
        }
    }
}

/// Every image's header, checked against the per-request pixel limit and the process-wide budget
/// before any pixel is decoded.
fn image_headers(
    images: &[Bytes],
    field: &str,
    limits: &DecodeLimits,
) -> Result<Vec<images::Header>> {
    let headers: Vec<images::Header> = images
        .iter()
        .enumerate()
        .map(|(i, bytes)| {
            images::header(bytes)
                .map_err(|reason| ServeError::invalid(format!("{field}[{i}]"), reason))
        })
        .collect::<Result<_>>()?;
    let pixels: u64 = headers.iter().map(images::Header::pixels).sum();
    if pixels > limits.max_request_pixels {
        return Err(ServeError::invalid(
            field,
            format!(
                "the images declare {pixels} pixels in all, more than the {} a request may decode",
                limits.max_request_pixels
            ),
        ));
    }
    if let Some((i, h)) = headers
        .iter()
        .enumerate()
        .find(|(_, h)| h.decoded_bytes > limits.budget.capacity())
    {
        return Err(ServeError::invalid(
            format!("{field}[{i}]"),
            format!(
                "{}x{} decodes to {} MiB, more than the daemon's decoded-image budget of {} MiB",
                h.width,
                h.height,
                h.decoded_bytes >> 20,
                limits.budget.capacity() >> 20
            ),
        ));
    }
    Ok(headers)
}

/// Preprocesses `count` frames, fetching each with `frame(i)` together with the budget reservation it
/// holds, released once the frame is preprocessed; `stop` is asked before each.
fn preprocess_all<'a>(
    preprocess: &Preprocess,
    count: usize,
    stop: &dyn Fn() -> bool,
    frame: impl Fn(usize) -> Result<(image::RgbImage, Option<images::Reservation<'a>>)>,
) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(count * preprocess.height * preprocess.width);
    for i in 0..count {
        if stop() {
            return Err(ServeError::Cancelled);
        }
        let (rgb, _held) = frame(i)?;
        out.extend(preprocess.apply(&rgb).into_iter().map(|v| v as f32 / 255.0));
    }
    Ok(out)
}

/// States from wire frames, `[N, c, H, W]`. Images are preprocessed with the model's own
/// preprocessing when resolved.
pub fn states(
    frames: &pb::Frames,
    field: &str,
    geo: InputGeometry,
    preprocess: Option<&Preprocess>,
    max_batch: usize,
) -> Result<States> {
    let per_state = geo.stack * geo.height * geo.width;
    match &frames.source {
        None => Err(ServeError::invalid(
            field,
            "set `tensor`, `images` or `rgb`",
        )),
        Some(pb::frames::Source::Rgb(t)) => {
            rgb_states(t, &format!("{field}.rgb"), geo, preprocess, max_batch)
        }
        Some(pb::frames::Source::Tensor(t)) => {
            let field = format!("{field}.tensor");
            let d = dense(t, &field)?;
            let n = match d.shape[..] {
                [c, h, w] if (c, h, w) == (geo.stack, geo.height, geo.width) => 1,
                [n, c, h, w] if (c, h, w) == (geo.stack, geo.height, geo.width) => n,
                _ => {
                    return Err(ServeError::invalid(
                        format!("{field}.shape"),
                        format!(
                            "{:?}, the model takes [{c}, {h}, {w}] or [N, {c}, {h}, {w}]",
                            d.shape,
                            c = geo.stack,
                            h = geo.height,
                            w = geo.width
                        ),
                    ))
                }
            };
            check_batch(n, max_batch, &format!("{field}.shape"))?;
            debug_assert_eq!(d.values.len(), n * per_state);
            Ok(States {
                count: n,
                source: StatesSource::Values(d.values),
            })
        }
        Some(pb::frames::Source::Images(images)) => {
            let field = format!("{field}.images");
            let Some(pre) = preprocess else {
                return Err(ServeError::FailedPrecondition(
                    "this model was trained without an image preprocessing; send tensors".into(),
                ));
            };
            let count = images.images.len();
            if count == 0 || count % geo.stack != 0 {
                return Err(ServeError::invalid(
                    &field,
                    format!("{count} images; send c = {} images per state", geo.stack),
                ));
            }
            let n = count / geo.stack;
            check_batch(n, max_batch, &field)?;
            Ok(States {
                count: n,
                source: StatesSource::Images {
                    field,
                    images: images.images.clone(),
                    preprocess: *pre,
                },
            })
        }
    }
}

/// Raw RGB u8 camera frames `[k, H, W, 3]` or `[H, W, 3]`-stacks as states of `c` frames each.
fn rgb_states(
    t: &pb::Tensor,
    field: &str,
    geo: InputGeometry,
    preprocess: Option<&Preprocess>,
    max_batch: usize,
) -> Result<States> {
    let Some(pre) = preprocess else {
        return Err(ServeError::FailedPrecondition(
            "this model was trained without an image preprocessing; send tensors".into(),
        ));
    };
    if t.dtype != pb::Dtype::U8 as i32 || t.data.is_empty() {
        return Err(ServeError::invalid(
            format!("{field}.dtype"),
            "raw frames are u8 RGB in `data`",
        ));
    }
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    let (k, h, w) = match shape[..] {
        [k, h, w, 3] => (k, h, w),
        _ => {
            return Err(ServeError::invalid(
                format!("{field}.shape"),
                format!("{shape:?}, raw frames are [N·c, H, W, 3]"),
            ))
        }
    };
    let side = MAX_IMAGE_SIDE as usize;
    if k == 0 || h == 0 || w == 0 || h > side || w > side || k % geo.stack != 0 {
        return Err(ServeError::invalid(
            format!("{field}.shape"),
            format!(
                "{shape:?}: need a multiple of c = {} frames, sides within 1..={side}",
                geo.stack
            ),
        ));
    }
    let bytes = k.checked_mul(h * w * 3);
    if bytes != Some(t.data.len()) {
        return Err(ServeError::invalid(
            format!("{field}.data"),
            format!(
                "{} bytes, shape {shape:?} needs {}",
                t.data.len(),
                k * h * w * 3
            ),
        ));
    }
    let n = k / geo.stack;
    check_batch(n, max_batch, &format!("{field}.shape"))?;
    Ok(States {
        count: n,
        source: StatesSource::Rgb {
            data: t.data.clone(),
            count: k,
            height: h,
            width: w,
            preprocess: *pre,
        },
    })
}

fn check_batch(n: usize, max_batch: usize, field: &str) -> Result<()> {
    if n > max_batch {
        return Err(ServeError::invalid(
            field,
            format!("batch {n} is above the limit {max_batch}"),
        ));
    }
    Ok(())
}

/// Latents `[L]` or `[N, L]` from a required wire tensor: `(N, values)`.
pub fn latents(
    t: Option<&pb::Tensor>,
    field: &str,
    latent: usize,
    max_batch: usize,
) -> Result<(usize, Vec<f32>)> {
    let t = t.ok_or_else(|| ServeError::invalid(field, "required"))?;
    let d = dense(t, field)?;
    let n = match d.shape[..] {
        [x] if x == latent => 1,
        [n, x] if x == latent => n,
        _ => {
            return Err(ServeError::invalid(
                format!("{field}.shape"),
                format!("{:?}, the latent is [{latent}] or [N, {latent}]", d.shape),
            ))
        }
    };
    check_batch(n, max_batch, &format!("{field}.shape"))?;
    Ok((n, d.values))
}

/// A validated Encode.
#[derive(Debug)]
pub struct EncodeCommand {
    pub states: States,
}

pub fn encode_command(
    req: &pb::EncodeRequest,
    model: &ModelShape,
    limits: &Limits,
) -> Result<EncodeCommand> {
    let frames = req
        .frames
        .as_ref()
        .ok_or_else(|| ServeError::invalid("frames", "required"))?;
    Ok(EncodeCommand {
        states: states(
            frames,
            "frames",
            model.input,
            model.preprocess.as_ref(),
            limits.max_batch,
        )?,
    })
}

/// A validated Decode.
#[derive(Debug)]
pub struct DecodeCommand {
    pub count: usize,
    pub latents: Vec<f32>,
    pub format: pb::FrameFormat,
}

pub fn decode_command(
    req: &pb::DecodeRequest,
    model: &ModelShape,
    limits: &Limits,
) -> Result<DecodeCommand> {
    let format = enum_field(req.format, "format")?;
    let (count, latents) = latents(
        req.latent.as_ref(),
        "latent",
        model.latent,
        limits.max_batch,
    )?;
    Ok(DecodeCommand {
        count,
        latents,
        format,
    })
}

/// Where a prediction starts.
#[derive(Debug)]
pub enum Start {
    Latent(Vec<f32>),
    /// One state, still to be encoded.
    States(States),
}

impl Start {
    pub fn lane(&self) -> Lane {
        match self {
            Start::Latent(_) => Lane::Fast,
            Start::States(s) => s.lane(),
        }
    }
}

/// A validated Predict (or PredictStream): where it starts and what to roll out from there.
#[derive(Debug)]
pub struct PredictCommand {
    pub start: Start,
    pub rollout: Rollout,
}

/// The part of a Predict that does not depend on the start.
#[derive(Debug)]
pub struct Rollout {
    /// `[K, h, n]`; empty when n = 0.
    pub controls: Vec<f32>,
    pub candidates: usize,
    pub horizon: usize,
    /// Predicted steps (1..=h) whose frames are decoded, ascending.
    pub frame_steps: Vec<usize>,
    pub format: pb::FrameFormat,
    /// PredictStream: steps per chunk.
    pub chunk_steps: usize,
    /// Unary Predict: return the read-out along each trajectory.
    pub readouts: bool,
    /// The reply's latents: F32 or F16.
    pub latent_dtype: pb::Dtype,
    /// Unary Predict: which latents the reply carries (`All`, `Last` or `None`; never `Unspecified`).
    pub latents: pb::LatentSelection,
}

impl Rollout {
    /// Frames the reply carries.
    pub fn frames_out(&self) -> usize {
        self.candidates * self.frame_steps.len()
    }

    /// Latent rows (of L values) the unary reply carries.
    pub fn latents_out(&self) -> usize {
        self.candidates
            * match self.latents {
                pb::LatentSelection::None => 0,
                pb::LatentSelection::Last => 1,
                pb::LatentSelection::All | pb::LatentSelection::Unspecified => self.horizon + 1,
            }
    }
}

pub fn predict_command(
    req: &pb::PredictRequest,
    model: &ModelShape,
    limits: &Limits,
) -> Result<PredictCommand> {
    let n = model.controls;
    let horizon = req.horizon as usize;
    if horizon == 0 || horizon > limits.max_horizon {
        return Err(ServeError::invalid(
            "horizon",
            format!("{horizon} must be within 1..={}", limits.max_horizon),
        ));
    }
    let start = match &req.start {
        None => return Err(ServeError::invalid("start", "set `frames` or `latent`")),
        Some(pb::predict_request::Start::Latent(t)) => {
            let (count, z) = latents(Some(t), "latent", model.latent, limits.max_batch)?;
            if count != 1 {
                return Err(ServeError::invalid(
                    "latent.shape",
                    "predict starts from one latent",
                ));
            }
            Start::Latent(z)
        }
        Some(pb::predict_request::Start::Frames(f)) => {
            let states = states(
                f,
                "frames",
                model.input,
                model.preprocess.as_ref(),
                limits.max_batch,
            )?;
            if states.count != 1 {
                return Err(ServeError::invalid(
                    "frames",
                    format!("predict starts from one state, got {}", states.count),
                ));
            }
            Start::States(states)
        }
    };
    let (candidates, controls) = match (&req.controls, n) {
        (None, 0) => (1, vec![]),
        (None, _) => {
            return Err(ServeError::invalid(
                "controls",
                format!("required: [{horizon}, {n}] or [K, {horizon}, {n}]"),
            ))
        }
        (Some(t), _) => {
            let d = dense(t, "controls")?;
            let k = match d.shape[..] {
                [h, m] if h == horizon && m == n => 1,
                [k, h, m] if h == horizon && m == n => k,
                _ => {
                    return Err(ServeError::invalid(
                        "controls.shape",
                        format!("{:?}, expected [{horizon}, {n}] or [K, {horizon}, {n}] (horizon {horizon}, n = {n})", d.shape),
                    ))
                }
            };
            if k > limits.max_candidates {
                return Err(ServeError::invalid(
                    "controls.shape",
                    format!("{k} candidates, the limit is {}", limits.max_candidates),
                ));
            }
            (k, d.values)
        }
    };
    let selection: pb::FrameSelection = enum_field(req.frame_selection, "frame_selection")?;
    let format: pb::FrameFormat = enum_field(req.format, "format")?;
    let latent_dtype = match enum_field(req.latent_dtype, "latent_dtype")? {
        pb::Dtype::Unspecified | pb::Dtype::F32 => pb::Dtype::F32,
        pb::Dtype::F16 => pb::Dtype::F16,
        pb::Dtype::U8 => {
            return Err(ServeError::invalid(
                "latent_dtype",
                "latents come as F32 or F16, not U8",
            ))
        }
    };
    let latents = match enum_field(req.latent_selection, "latent_selection")? {
        pb::LatentSelection::Unspecified => pb::LatentSelection::All,
        selection => selection,
    };
    let frame_steps: Vec<usize> = match selection {
        pb::FrameSelection::Unspecified | pb::FrameSelection::None => vec![],
        pb::FrameSelection::Last => vec![horizon],
        pb::FrameSelection::Every => {
            let stride = (req.frame_stride as usize).max(1);
            let mut steps: Vec<usize> = (stride..=horizon).step_by(stride).collect();
            if steps.last() != Some(&horizon) {
                steps.push(horizon);
            }
            steps
        }
    };
    let rollout = Rollout {
        controls,
        candidates,
        horizon,
        frame_steps,
        format,
        chunk_steps: match req.chunk_steps {
            0 => 10,
            c => c as usize,
        },
        readouts: req.readouts,
        latent_dtype,
        latents,
    };
    let frames_out = rollout.frames_out();
    if frames_out > limits.max_batch * 16 {
        return Err(ServeError::invalid(
            "frame_selection",
            format!(
                "{frames_out} frames requested, the limit is {}",
                limits.max_batch * 16
            ),
        ));
    }
    Ok(PredictCommand { start, rollout })
}

/// A validated Plan.
#[derive(Debug)]
pub struct PlanCommand {
    pub start: Start,
    pub task: crate::control::Task,
    pub method: crate::control::Method,
    /// CEM's initial mean `[h, n]`, if the client sent one.
    pub warm_start: Option<Vec<f32>>,
}

/// Most candidates × horizon a CEM plan may roll out per round.
const MAX_PLAN_STEPS: usize = 1024 * 1000;

pub fn plan_command(
    req: &pb::PlanRequest,
    model: &ModelShape,
    served: &crate::infer::Inference,
    limits: &Limits,
) -> Result<PlanCommand> {
    let start = match &req.start {
        None => return Err(ServeError::invalid("start", "set `frames` or `latent`")),
        Some(pb::plan_request::Start::Latent(t)) => {
            let (count, z) = latents(Some(t), "latent", model.latent, 1)?;
            debug_assert_eq!(count, 1);
            Start::Latent(z)
        }
        Some(pb::plan_request::Start::Frames(f)) => {
            let states = states(f, "frames", model.input, model.preprocess.as_ref(), 1)?;
            Start::States(states)
        }
    };
    let (task, method, warm_start) = plan_task(req, served, limits)?;
    Ok(PlanCommand {
        start,
        task,
        method,
        warm_start,
    })
}

/// The task, method and warm start of a Plan request (or of a Control session's setup). A request
/// that names no goal (no `goal` message, or one with neither target nor cost) gets the model's own
/// task; its horizon then defaults to that task's, and its weights to the task's unless given.
#[allow(clippy::type_complexity)]
pub fn plan_task(
    req: &pb::PlanRequest,
    model: &crate::infer::Inference,
    limits: &Limits,
) -> Result<(
    crate::control::Task,
    crate::control::Method,
    Option<Vec<f32>>,
)> {
    use crate::control::{CemSettings, Method, Task};
    use crate::goal::Goal;
    let outputs: &[String] = model.readout.as_ref().map_or(&[], |r| &r.names);
    let no_goal = pb::Goal::default();
    let goal_msg = req.goal.as_ref().unwrap_or(&no_goal);
    let named_goal = !goal_msg.target.is_empty() || !goal_msg.cost.is_empty();
    let (goal, default_horizon, default_planner) = if named_goal {
        if !goal_msg.cost.is_empty() && (!goal_msg.target.is_empty() || !goal_msg.linear.is_empty())
        {
            return Err(ServeError::invalid(
                "goal.cost",
                "set either `target` (with `linear`) or `cost`, not both",
            ));
        }
        let goal = if goal_msg.cost.is_empty() {
            Goal {
                target: goal_msg.target.clone(),
                q: req.q.clone(),
                linear: goal_msg.linear.clone(),
                r: req.r,
            }
        } else {
            let mut goal = Goal::named(&goal_msg.cost, outputs)?;
            if req.r != 0.0 {
                goal.r = req.r;
            }
            goal
        };
        let planner = goal.default_planner();
        (goal, None, planner)
    } else {
        let task = model.default_task().ok_or_else(|| {
            ServeError::invalid(
                "goal",
                "required: `target` or `cost` (this model has no default task; `cknet task` sets one)",
            )
        })?;
        let mut goal = task.goal.clone();
        if !req.q.is_empty() {
            goal.q.clone_from(&req.q);
        }
        if req.r != 0.0 {
            goal.r = req.r;
        }
        (goal, Some(task.horizon), task.planner())
    };
    let horizon = match (req.horizon as usize, default_horizon) {
        (0, Some(h)) => h,
        (h, _) => h,
    };
    if horizon == 0 || horizon > limits.max_horizon {
        return Err(ServeError::invalid(
            "horizon",
            format!("{horizon} must be within 1..={}", limits.max_horizon),
        ));
    }
    let method_field: pb::PlanMethod = enum_field(req.method, "method")?;
    let candidates = match req.candidates {
        0 => CemSettings::default().candidates,
        k => k as usize,
    };
    if candidates > limits.max_candidates || candidates * horizon > MAX_PLAN_STEPS {
        return Err(ServeError::invalid(
            "candidates",
            format!(
                "{candidates} candidates × {horizon} steps; the limits are {} candidates and {MAX_PLAN_STEPS} candidate-steps",
                limits.max_candidates
            ),
        ));
    }
    let iterations = match req.iterations {
        0 => CemSettings::default().iterations,
        i if i <= 20 => i as usize,
        i => {
            return Err(ServeError::invalid(
                "iterations",
                format!("{i} rounds, the limit is 20"),
            ))
        }
    };
    let cem = CemSettings {
        candidates,
        iterations,
        elites: (candidates / 10).max(2),
        seed: req.seed,
        ..Default::default()
    };
    let kind = crate::wire::planner_kind(method_field).unwrap_or(default_planner);
    let method = Method::of(kind, cem);
    let warm_start = match &req.warm_start {
        None => None,
        Some(t) => {
            let d = dense(t, "warm_start")?;
            if d.shape != [horizon, model.controls()] {
                return Err(ServeError::invalid(
                    "warm_start.shape",
                    format!("{:?}, expected [{horizon}, {}]", d.shape, model.controls()),
                ));
            }
            Some(d.values)
        }
    };
    let mut task = Task::within(model, goal, horizon);
    if let Some(lo) = req.u_min {
        task.u_min = vec![lo];
    }
    if let Some(hi) = req.u_max {
        task.u_max = vec![hi];
    }
    Ok((task, method, warm_start))
}

/// One frame of a Control session: `[H, W]` values of the model's input, resolved in the pool.
pub fn control_frame(obs: &pb::Observation, model: &ModelShape) -> Result<States> {
    let frame = obs
        .frame
        .as_ref()
        .ok_or_else(|| ServeError::invalid("frame", "required after the setup message"))?;
    let one = InputGeometry {
        stack: 1,
        ..model.input
    };
    states(frame, "frame", one, model.preprocess.as_ref(), 1)
}

/// Bytes a unary Predict reply takes: the latents in their dtype and the frames as u8 (or PNG, counted
/// as raw u8: an upper bound for 8-bit gray) or f32.
pub fn predict_reply_bytes(rollout: &Rollout, model: &ModelShape) -> usize {
    wire_bytes(rollout, model, rollout.latents_out(), rollout.frames_out())
}

/// Bytes of `latents` latent rows and `frames` frames in `rollout`'s dtype and frame format.
fn wire_bytes(rollout: &Rollout, model: &ModelShape, latents: usize, frames: usize) -> usize {
    let latent_bytes = match rollout.latent_dtype {
        pb::Dtype::F16 => 2,
        _ => 4,
    };
    let frame_bytes = match rollout.format {
        pb::FrameFormat::U8 | pb::FrameFormat::Png => 1,
        _ => 4,
    };
    latents * model.latent * latent_bytes + frames * model.frame_values() * frame_bytes
}

/// PredictStream chunks that may exist at once: the channel's, the one being sent and the one being
/// built.
pub const STREAM_CHUNKS_HELD: usize = STREAM_BUFFER + 2;
/// Chunks a PredictStream buffers for a slow reader.
pub const STREAM_BUFFER: usize = 4;

/// Bytes a PredictStream holds at most: the whole latent trajectories (computed first, kept to the
/// end, f32) and [`STREAM_CHUNKS_HELD`] chunks, each counted twice (the message and its encoding).
pub fn predict_stream_bytes(rollout: &Rollout, model: &ModelShape) -> usize {
    let trajectories = rollout.candidates * (rollout.horizon + 1) * model.latent * 4;
    let steps = rollout.chunk_steps.min(rollout.horizon + 1);
    let frames = rollout.candidates * rollout.frame_steps.len().min(steps);
    let chunk = wire_bytes(rollout, model, rollout.candidates * steps, frames);
    trajectories + STREAM_CHUNKS_HELD * 2 * chunk
}

/// [`finite_result`] for `candidates` trajectories of the linear system, `[K, h + 1, L]`, looking at
/// each one's last state only: a non-finite z_i makes every coordinate of A z_i + B u_i non-finite
/// (inf times any entry of A, zero included, is ±inf or NaN, and sums with them stay so), so a
/// trajectory that left f32's range anywhere ends outside it. The full scan runs only to name the
/// first bad element.
pub fn finite_trajectories(
    latents: &[f32],
    candidates: usize,
    latent: usize,
    field: &str,
) -> Result<()> {
    let traj = latents.len() / candidates.max(1);
    let ends_finite = latents
        .chunks_exact(traj.max(1))
        .all(|t| t[traj - latent.min(traj)..].iter().all(|v| v.is_finite()));
    if ends_finite {
        return Ok(());
    }
    finite_result(latents, field)
}

/// Refuses results that left f32's range: finite inputs (e.g. latents of 3e38) can overflow.
pub fn finite_result(values: &[f32], field: &str) -> Result<()> {
    // Whole chunks without an early exit vectorise (a 64 × 120-step reply is 250 000 values); the
    // position is looked for only when there is something to report.
    let finite = |chunk: &[f32]| chunk.iter().fold(true, |ok, v| ok & v.is_finite());
    if values.chunks(256).all(finite) {
        return Ok(());
    }
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(ServeError::invalid(
            field,
            format!(
                "the result overflowed f32 at element {i}; the input is too large for this model"
            ),
        )),
    }
}

/// Output frames `[lead..., c', H, W]` in the requested format.
pub fn decoded_frames(
    format: pb::FrameFormat,
    shape: &[usize],
    values: Vec<f32>,
) -> pb::DecodedFrames {
    let n = shape.len();
    let (h, w) = (shape[n - 2], shape[n - 1]);
    match format {
        pb::FrameFormat::Unspecified | pb::FrameFormat::F32 => pb::DecodedFrames {
            tensor: Some(tensor_owned(shape, values)),
            png: vec![],
        },
        pb::FrameFormat::U8 => pb::DecodedFrames {
            tensor: Some(pb::Tensor {
                shape: shape.iter().map(|&d| d as u32).collect(),
                dtype: pb::Dtype::U8 as i32,
                data: Bytes::from(
                    values
                        .iter()
                        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                        .collect::<Vec<u8>>(),
                ),
                values: vec![],
            }),
            png: vec![],
        },
        pb::FrameFormat::Png => pb::DecodedFrames {
            tensor: None,
            png: values
                .chunks_exact(h * w)
                .map(|plane| {
                    let img = crate::imageio::gray_from_unit(plane, h, w);
                    Bytes::from(crate::imageio::png_bytes(&image::DynamicImage::ImageLuma8(
                        img,
                    )))
                })
                .collect(),
        },
    }
}

/// Reads an enum field, naming it when the value is unknown.
pub fn enum_field<E: TryFrom<i32>>(value: i32, field: &str) -> Result<E> {
    E::try_from(value)
        .map_err(|_| ServeError::invalid(field, format!("unknown enum value {value}")))
}
