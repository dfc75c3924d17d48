//! Requests parsed into typed commands: every malformed field becomes `INVALID_ARGUMENT` naming it.

use super::engine::Lane;
use super::error::{Result, ServeError};
use super::limits::Limits;
use super::shape::ModelShape;
use super::states::{latents, states, States};
use crate::wire::{dense, pb};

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
    /// Re-encode every k steps (0: never), [`crate::infer::Inference::predict_reencoded`].
    pub reencode_every: usize,
}

impl Rollout {
    /// Frames the reply carries.
    pub fn frames_out(&self) -> usize {
        self.candidates * self.frame_steps.len()
    }

    /// Latent rows (of L values) the unary reply carries.
    /// Latents decoded by re-encoding: K·c per re-encoded step (`c_behind` + 1 = c or 1).
    pub fn reencoded_decodes(&self, c_behind: usize) -> usize {
        match self.reencode_every {
            0 => 0,
            k => self.candidates * (self.horizon.saturating_sub(1) / k) * (c_behind + 1),
        }
    }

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
        reencode_every: req.reencode_every as usize,
    };
    let c_behind = crate::infer::frames_behind(model.input.stack, model.out_channels);
    if rollout.reencode_every > 0 && rollout.reencode_every < c_behind {
        return Err(ServeError::invalid(
            "reencode_every",
            format!(
                "{}: the model stacks {} frames and decodes the newest, so at least {c_behind}",
                rollout.reencode_every, model.input.stack
            ),
        ));
    }
    let decodes = rollout.reencoded_decodes(c_behind);
    if decodes > limits.max_batch * 16 {
        return Err(ServeError::invalid(
            "reencode_every",
            format!(
                "{decodes} latents to decode for re-encoding, the limit is {}; re-encode less often \
                 or roll out fewer candidates",
                limits.max_batch * 16
            ),
        ));
    }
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
    // What the request leaves unset comes from here: the model's task, or for a goal of the
    // request's own, the planner defaults.
    let base = if named_goal {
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
        crate::goal::DefaultTask {
            goal,
            horizon: 0,
            planner: None,
            terminal_cost: None,
            cem: Default::default(),
        }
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
        crate::goal::DefaultTask {
            goal,
            ..task.clone()
        }
    };
    let horizon = match req.horizon {
        0 => base.horizon,
        h => h as usize,
    };
    if horizon == 0 || horizon > limits.max_horizon {
        return Err(ServeError::invalid(
            "horizon",
            format!("{horizon} must be within 1..={}", limits.max_horizon),
        ));
    }
    let method_field: pb::PlanMethod = enum_field(req.method, "method")?;
    let defaults = base.cem.over(CemSettings::default());
    let candidates = match req.candidates {
        0 => defaults.candidates,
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
        0 => defaults.iterations,
        i if i <= 20 => i as usize,
        i => {
            return Err(ServeError::invalid(
                "iterations",
                format!("{i} rounds, the limit is 20"),
            ))
        }
    };
    let init_std = match req.init_std {
        None => defaults.init_std,
        Some(s) if crate::goal::valid_init_std(s) => s,
        Some(s) => {
            return Err(ServeError::invalid(
                "init_std",
                format!(
                    "{s} must be in (0, {}] half-ranges",
                    crate::goal::MAX_INIT_STD
                ),
            ))
        }
    };
    let kind = crate::wire::planner_kind(method_field).unwrap_or(base.planner());
    let reencode_every = req.reencode_every as usize;
    if reencode_every > 0 {
        if kind != crate::goal::PlannerKind::Cem {
            return Err(ServeError::invalid(
                "reencode_every",
                "LQR and MPC plan on (A, B) alone; only CEM re-encodes its candidates",
            ));
        }
        let steps = model
            .reencoded_steps(horizon, reencode_every)
            .map_err(|e| ServeError::invalid("reencode_every", e.to_string()))?;
        // Over all rounds: the planner's rollouts cannot be stopped once the plan has started, so
        // the bound is what one call may hold a compute thread for.
        let m = &model.config.model;
        let per_round =
            candidates * steps.len() * (crate::infer::frames_behind(m.stack, m.out_channels) + 1);
        let decodes = per_round * iterations;
        if decodes > limits.max_batch * 16 {
            return Err(ServeError::invalid(
                "reencode_every",
                format!(
                    "{decodes} latents to decode over {iterations} rounds, the limit is {}; \
                     re-encode less often, or sample fewer candidates or rounds",
                    limits.max_batch * 16
                ),
            ));
        }
    }
    let cem = CemSettings {
        candidates,
        iterations,
        elites: (candidates / 10).max(2),
        init_std,
        seed: req.seed,
        reencode_every,
    };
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
    let terminal_cost = req.terminal_cost.unwrap_or(base.terminal_cost());
    let mut task = Task::within(model, base.goal, horizon);
    task.terminal_cost = terminal_cost;
    if let Some(lo) = req.u_min {
        task.u_min = vec![lo];
    }
    if let Some(hi) = req.u_max {
        task.u_max = vec![hi];
    }
    Ok((task, method, warm_start))
}

/// Reads an enum field, naming it when the value is unknown.
pub fn enum_field<E: TryFrom<i32>>(value: i32, field: &str) -> Result<E> {
    E::try_from(value)
        .map_err(|_| ServeError::invalid(field, format!("unknown enum value {value}")))
}
