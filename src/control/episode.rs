//! The closed loop: a built-in simulator is the plant, a controller sees only its rendered frames.

use super::{Planner, Result};
use crate::env::{EnvKind, Preprocess, Simulator};
use crate::infer::Inference;
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

/// Where one control step's time went, in milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTiming {
    pub preprocess_ms: f64,
    /// In-process controllers: encoding and planning.
    pub encode_ms: f64,
    pub plan_ms: f64,
    /// Remote controllers: the Plan call, in which the daemon encodes and plans.
    pub rpc_ms: f64,
}

impl StepTiming {
    /// From the camera frame to the control (rendering is the plant's, not the controller's).
    pub fn control_ms(&self) -> f64 {
        self.preprocess_ms + self.encode_ms + self.plan_ms + self.rpc_ms
    }
}

/// The next control and what it cost to compute.
#[derive(Debug, Clone)]
pub struct Action {
    pub u: Vec<f64>,
    /// The read-out the controller believes the system is in now.
    pub readout: Vec<f64>,
    pub timing: StepTiming,
}

/// Anything that maps camera frames to controls.
pub trait Controller {
    /// A new episode: forget frames and warm starts.
    fn reset(&mut self) -> Result<()>;
    /// The control for the newest frame.
    fn act(&mut self, frame: &image::RgbImage) -> Result<Action>;
}

/// The last `c` model-input planes, oldest first; the first plane of an episode fills the stack (a
/// system at rest looks the same in every frame).
#[derive(Debug, Clone)]
pub struct PlaneStack {
    depth: usize,
    planes: VecDeque<Vec<f32>>,
}

impl PlaneStack {
    pub fn new(depth: usize) -> Self {
        Self {
            depth,
            planes: VecDeque::with_capacity(depth),
        }
    }

    pub fn clear(&mut self) {
        self.planes.clear();
    }

    /// c, the planes a state stacks.
    pub fn depth(&self) -> usize {
        self.depth
    }

    /// Adds the newest plane `[H, W]`; returns the state `[c, H, W]`.
    pub fn push(&mut self, plane: Vec<f32>) -> Vec<f32> {
        while self.planes.len() < self.depth.saturating_sub(1) {
            self.planes.push_back(plane.clone());
        }
        if self.planes.len() == self.depth {
            self.planes.pop_front();
        }
        self.planes.push_back(plane);
        self.planes.iter().flatten().copied().collect()
    }
}

/// Camera frames preprocessed into a [`PlaneStack`].
#[derive(Debug, Clone)]
pub struct FrameStack {
    preprocess: Preprocess,
    planes: PlaneStack,
}

impl FrameStack {
    pub fn new(preprocess: Preprocess, depth: usize) -> Self {
        Self {
            preprocess,
            planes: PlaneStack::new(depth),
        }
    }

    pub fn clear(&mut self) {
        self.planes.clear();
    }

    /// The stack `model` reads camera frames through, or why it cannot see them.
    pub fn of_model(model: &Inference) -> std::result::Result<Self, &'static str> {
        let m = &model.config.model;
        let preprocess = m
            .preprocess
            .ok_or("the model records no image preprocessing; it cannot see camera frames")?;
        Ok(Self::new(preprocess, m.stack))
    }

    pub fn preprocess(&self) -> Preprocess {
        self.preprocess
    }

    /// Adds a camera frame; returns the state `[c, H, W]`.
    pub fn push(&mut self, frame: &image::RgbImage) -> Vec<f32> {
        let pixels: Vec<f32> = self
            .preprocess
            .apply(frame)
            .into_iter()
            .map(|v| v as f32 / 255.0)
            .collect();
        self.planes.push(pixels)
    }
}

/// A controller in this process: preprocess, encode, plan.
pub struct LocalController {
    model: Arc<Inference>,
    planner: Planner,
    stack: FrameStack,
}

impl LocalController {
    pub fn new(model: Arc<Inference>, planner: Planner) -> std::result::Result<Self, String> {
        let stack = FrameStack::of_model(&model)?;
        Ok(Self {
            model,
            planner,
            stack,
        })
    }
}

impl Controller for LocalController {
    fn reset(&mut self) -> Result<()> {
        self.stack.clear();
        self.planner.reset();
        Ok(())
    }

    fn act(&mut self, frame: &image::RgbImage) -> Result<Action> {
        let t0 = Instant::now();
        let state = self.stack.push(frame);
        let t1 = Instant::now();
        let z = self.model.encode(&state)?.mean;
        let t2 = Instant::now();
        let plan = self.planner.plan_observed(&z)?;
        let t3 = Instant::now();
        let m = self.model.readout.as_ref().map_or(0, |r| r.outputs());
        let n = self.model.controls();
        Ok(Action {
            u: plan.controls[..n].iter().map(|&v| v as f64).collect(),
            readout: plan.readouts[..m].to_vec(),
            timing: StepTiming {
                preprocess_ms: ms(t1 - t0),
                encode_ms: ms(t2 - t1),
                plan_ms: ms(t3 - t2),
                rpc_ms: 0.0,
            },
        })
    }
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// The task's definition of success, Gymnasium's: MountainCar reaches the flag (x ≥ 0.45) within
/// 999 steps; CartPole stays within |θ| < 12° and |x| < 2.4 for 500 steps.
pub fn step_limit(env: EnvKind) -> usize {
    match env {
        EnvKind::MountainCar => 999,
        EnvKind::CartPole => 500,
    }
}

/// How one episode went.
#[derive(Debug, Clone)]
pub struct Episode {
    pub success: bool,
    pub steps: usize,
    pub timings: Vec<StepTiming>,
    /// True state after each step.
    pub states: Vec<Vec<f64>>,
    /// The controller's read-out at each step.
    pub readouts: Vec<Vec<f64>>,
    pub controls: Vec<f64>,
    /// Every `keep_every`-th rendered frame, for a strip.
    pub frames: Vec<image::RgbImage>,
}

/// Runs `controller` on `sim` until success, failure or the step limit.
pub fn run(
    sim: &mut dyn Simulator,
    controller: &mut dyn Controller,
    max_steps: usize,
    keep_every: Option<usize>,
) -> Result<Episode> {
    controller.reset()?;
    drive(sim, max_steps, keep_every, &mut |sim| {
        controller.act(&sim.render())
    })
}

/// [`run`] for a controller that reads the simulator's true state instead of its frames, such as
/// [`super::reference::StateLqr`]: the reference the pixel controllers are measured against.
pub fn run_on_state(
    sim: &mut dyn Simulator,
    control: &mut dyn FnMut(&[f64]) -> f64,
    max_steps: usize,
) -> Result<Episode> {
    drive(sim, max_steps, None, &mut |sim| {
        let state = sim.state();
        Ok(Action {
            u: vec![control(&state)],
            readout: state,
            timing: StepTiming::default(),
        })
    })
}

fn drive(
    sim: &mut dyn Simulator,
    max_steps: usize,
    keep_every: Option<usize>,
    act: &mut dyn FnMut(&dyn Simulator) -> Result<Action>,
) -> Result<Episode> {
    let env = sim.kind();
    let mut episode = Episode {
        success: false,
        steps: 0,
        timings: Vec::new(),
        states: Vec::new(),
        readouts: Vec::new(),
        controls: Vec::new(),
        frames: Vec::new(),
    };
    for step in 0..max_steps {
        if keep_every.is_some_and(|k| step % k == 0) {
            episode.frames.push(sim.render());
        }
        let action = act(sim)?;
        let outcome = sim.step(action.u[0]);
        episode.steps = step + 1;
        episode.timings.push(action.timing);
        episode.states.push(sim.state());
        episode.readouts.push(action.readout);
        episode.controls.push(action.u[0]);
        match env {
            EnvKind::MountainCar if outcome.terminated => {
                episode.success = true;
                break;
            }
            EnvKind::CartPole if outcome.terminated => break,
            _ => {}
        }
    }
    if env == EnvKind::CartPole {
        episode.success = episode.steps == max_steps
            && episode
                .states
                .last()
                .is_some_and(|s| s[0].abs() < 2.4 && s[2].abs() < 12f64.to_radians());
    }
    Ok(episode)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_frame_fills_the_stack_and_later_ones_shift_it() {
        let mut pre = Preprocess::mountaincar();
        pre.height = 4;
        pre.width = 4;
        let mut stack = FrameStack::new(pre, 2);
        let white = image::RgbImage::from_pixel(60, 40, image::Rgb([255, 255, 255]));
        let black = image::RgbImage::from_pixel(60, 40, image::Rgb([0, 0, 0]));
        let s = stack.push(&white);
        assert_eq!(s.len(), 32);
        assert!(s.iter().all(|&v| v == 1.0));
        let s = stack.push(&black);
        assert!(s[..16].iter().all(|&v| v == 1.0), "oldest first");
        assert!(s[16..].iter().all(|&v| v == 0.0));
        let s = stack.push(&white);
        assert!(s[..16].iter().all(|&v| v == 0.0));
    }
}
