//! Gymnasium `MountainCarContinuous-v0`; the state is stored as f32 after each step, as Gymnasium does.

use super::cartpole::rotate;
use super::raster::{Canvas, Rgb};
use super::{uniform, EnvKind, Simulator, StepOutcome};
use rand::RngCore;

pub const MIN_POSITION: f64 = -1.2;
pub const MAX_POSITION: f64 = 0.6;
pub const MAX_SPEED: f64 = 0.07;
pub const GOAL_POSITION: f64 = 0.45;
pub const GOAL_VELOCITY: f64 = 0.0;
pub const POWER: f64 = 0.0015;

#[derive(Debug, Clone)]
pub struct MountainCar {
    pub position: f32,
    pub velocity: f32,
}

/// Track height at `x` (Gymnasium's `_height`).
pub fn height(x: f64) -> f64 {
    (3.0 * x).sin() * 0.45 + 0.55
}

impl MountainCar {
    pub fn new(position: f64, velocity: f64) -> Self {
        Self {
            position: position as f32,
            velocity: velocity as f32,
        }
    }

    /// Gymnasium's reset: position uniform in [-0.6, -0.4), velocity 0.
    pub fn reset(rng: &mut dyn RngCore) -> Self {
        Self::new(uniform(rng, -0.6, -0.4), 0.0)
    }

    /// Mechanical energy per unit mass in the simulator's units: `v²/2 + (0.0025/3)·sin(3x)`.
    /// The gravity term of the step is minus the derivative of the potential.
    pub fn energy(position: f64, velocity: f64) -> f64 {
        0.5 * velocity * velocity + 0.0025 / 3.0 * (3.0 * position).sin()
    }
}

impl Simulator for MountainCar {
    fn kind(&self) -> EnvKind {
        EnvKind::MountainCar
    }

    fn state(&self) -> Vec<f64> {
        vec![self.position as f64, self.velocity as f64]
    }

    fn step(&mut self, u: f64) -> StepOutcome {
        // The action space is float32.
        let action = u as f32 as f64;
        let mut position = self.position as f64;
        let mut velocity = self.velocity as f64;
        let force = action.clamp(-1.0, 1.0);
        velocity += force * POWER - 0.0025 * (3.0 * position).cos();
        velocity = velocity.clamp(-MAX_SPEED, MAX_SPEED);
        position += velocity;
        position = position.clamp(MIN_POSITION, MAX_POSITION);
        if position == MIN_POSITION && velocity < 0.0 {
            velocity = 0.0;
        }
        let terminated = position >= GOAL_POSITION && velocity >= GOAL_VELOCITY;
        let mut reward = if terminated { 100.0 } else { 0.0 };
        reward -= action.powi(2) * 0.1;
        self.position = position as f32;
        self.velocity = velocity as f32;
        StepOutcome { reward, terminated }
    }

    fn render(&self) -> image::RgbImage {
        render(self.position as f64)
    }
}

/// Gymnasium's MountainCar scene with the car at `pos`.
pub fn render(pos: f64) -> image::RgbImage {
    let (width, height_px) = (600u32, 400u32);
    let world_width = MAX_POSITION - MIN_POSITION;
    let scale = width as f64 / world_width;
    let (car_width, car_height) = (40.0, 20.0);
    let mut canvas = Canvas::new(width, height_px);

    let curve: Vec<(f64, f64)> = (0..100)
        .map(|i| {
            let x = MIN_POSITION + (MAX_POSITION - MIN_POSITION) * i as f64 / 99.0;
            ((x - MIN_POSITION) * scale, height(x) * scale)
        })
        .collect();
    canvas.aa_polyline(&curve, Rgb(0, 0, 0));

    let clearance = 10.0;
    let angle = (3.0 * pos).cos();
    let base_x = (pos - MIN_POSITION) * scale;
    let base_y = clearance + height(pos) * scale;
    let (l, r, t, b) = (-car_width / 2.0, car_width / 2.0, car_height, 0.0);
    let car = [(l, b), (l, t), (r, t), (r, b)].map(|p| {
        let (px, py) = rotate(p, angle);
        (px + base_x, py + base_y)
    });
    canvas.fill_convex_polygon(&car, Rgb(0, 0, 0));

    for wheel in [(car_width / 4.0, 0.0), (-car_width / 4.0, 0.0)] {
        let (px, py) = rotate(wheel, angle);
        let (wx, wy) = ((px + base_x) as i64, (py + base_y) as i64);
        canvas.fill_circle(
            wx as f64,
            wy as f64,
            (car_height / 2.5).trunc(),
            Rgb(128, 128, 128),
        );
    }

    let flag_x = ((GOAL_POSITION - MIN_POSITION) * scale) as i64;
    let flag_y1 = (height(GOAL_POSITION) * scale) as i64;
    let flag_y2 = flag_y1 + 50;
    canvas.vline(flag_x, flag_y1, flag_y2, Rgb(0, 0, 0));
    let (fx, fy) = (flag_x as f64, flag_y2 as f64);
    canvas.fill_convex_polygon(
        &[(fx, fy), (fx, fy - 10.0), (fx + 25.0, fy - 5.0)],
        Rgb(204, 204, 0),
    );
    canvas.into_image()
}
