//! Cart-pole with a continuous force: Gymnasium `CartPole-v1` physics, Euler integrator, in f64.

use super::raster::{Canvas, Rgb};
use super::{uniform, EnvKind, Simulator, StepOutcome};
use rand::RngCore;

pub const GRAVITY: f64 = 9.8;
pub const MASS_CART: f64 = 1.0;
pub const MASS_POLE: f64 = 0.1;
/// Half the pole's length, as Gymnasium names it.
pub const LENGTH: f64 = 0.5;
pub const FORCE_MAG: f64 = 10.0;
pub const TAU: f64 = 0.02;
pub const X_THRESHOLD: f64 = 2.4;

/// `12 * 2 * pi / 360`, evaluated in Gymnasium's order.
pub fn theta_threshold() -> f64 {
    12.0 * 2.0 * std::f64::consts::PI / 360.0
}

#[derive(Debug, Clone)]
pub struct CartPole {
    /// x, x_dot, theta, theta_dot.
    pub state: [f64; 4],
    steps_beyond_terminated: Option<usize>,
}

impl CartPole {
    pub fn new(state: [f64; 4]) -> Self {
        Self {
            state,
            steps_beyond_terminated: None,
        }
    }

    /// Gymnasium's reset: every component uniform in [-0.05, 0.05).
    pub fn reset(rng: &mut dyn RngCore) -> Self {
        Self::new(std::array::from_fn(|_| uniform(rng, -0.05, 0.05)))
    }

    pub fn is_terminal(state: &[f64; 4]) -> bool {
        let th = theta_threshold();
        state[0] < -X_THRESHOLD || state[0] > X_THRESHOLD || state[2] < -th || state[2] > th
    }
}

impl Simulator for CartPole {
    fn kind(&self) -> EnvKind {
        EnvKind::CartPole
    }

    fn state(&self) -> Vec<f64> {
        self.state.to_vec()
    }

    fn step(&mut self, u: f64) -> StepOutcome {
        let [x, x_dot, theta, theta_dot] = self.state;
        let force = u.clamp(-1.0, 1.0) * FORCE_MAG;
        let total_mass = MASS_POLE + MASS_CART;
        let polemass_length = MASS_POLE * LENGTH;
        let costheta = theta.cos();
        let sintheta = theta.sin();
        // Same operation order as Gymnasium, so u = ±1 reproduces its discrete step bit for bit.
        let temp = (force + polemass_length * (theta_dot * theta_dot) * sintheta) / total_mass;
        let thetaacc = (GRAVITY * sintheta - costheta * temp)
            / (LENGTH * (4.0 / 3.0 - MASS_POLE * (costheta * costheta) / total_mass));
        let xacc = temp - polemass_length * thetaacc * costheta / total_mass;
        self.state = [
            x + TAU * x_dot,
            x_dot + TAU * xacc,
            theta + TAU * theta_dot,
            theta_dot + TAU * thetaacc,
        ];
        let terminated = Self::is_terminal(&self.state);
        let reward = if !terminated {
            1.0
        } else if self.steps_beyond_terminated.is_none() {
            self.steps_beyond_terminated = Some(0);
            1.0
        } else {
            *self.steps_beyond_terminated.as_mut().expect("set above") += 1;
            0.0
        };
        StepOutcome { reward, terminated }
    }

    fn render(&self) -> image::RgbImage {
        render(&self.state)
    }
}

/// Gymnasium's CartPole scene for `state`.
pub fn render(state: &[f64; 4]) -> image::RgbImage {
    let (width, height) = (600u32, 400u32);
    let world_width = X_THRESHOLD * 2.0;
    let scale = width as f64 / world_width;
    let pole_width = 10.0;
    let pole_len = scale * (2.0 * LENGTH);
    let (cart_width, cart_height) = (50.0, 30.0);
    let mut canvas = Canvas::new(width, height);

    let (l, r, t, b) = (
        -cart_width / 2.0,
        cart_width / 2.0,
        cart_height / 2.0,
        -cart_height / 2.0,
    );
    let axle_offset = cart_height / 4.0;
    let cart_x = state[0] * scale + width as f64 / 2.0;
    let cart_y = 100.0;
    let cart = [(l, b), (l, t), (r, t), (r, b)].map(|(px, py)| (px + cart_x, py + cart_y));
    canvas.fill_convex_polygon(&cart, Rgb(0, 0, 0));

    let (l, r, t, b) = (
        -pole_width / 2.0,
        pole_width / 2.0,
        pole_len - pole_width / 2.0,
        -pole_width / 2.0,
    );
    let pole = [(l, b), (l, t), (r, t), (r, b)].map(|p| {
        let (px, py) = rotate(p, -state[2]);
        (px + cart_x, py + cart_y + axle_offset)
    });
    canvas.fill_convex_polygon(&pole, Rgb(202, 152, 101));

    // Gymnasium truncates the axle centre and radius to integers.
    canvas.fill_circle(
        (cart_x as i64) as f64,
        ((cart_y + axle_offset) as i64) as f64,
        (pole_width / 2.0).trunc(),
        Rgb(129, 132, 203),
    );
    canvas.hline(0, width as i64, cart_y as i64, Rgb(0, 0, 0));
    canvas.into_image()
}

/// pygame's `Vector2.rotate_rad`: counter-clockwise in y-up coordinates.
pub(crate) fn rotate((x, y): (f64, f64), angle: f64) -> (f64, f64) {
    let (s, c) = angle.sin_cos();
    (x * c - y * s, x * s + y * c)
}
