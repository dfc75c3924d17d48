//! Where the object (cart, car) is in a frame: the centroid of its dark pixels. The scenes are a dark
//! object on a light background, so this needs no model and scores any frame the same way.

/// A pixel darker than this belongs to the object.
pub const DARK: f32 = 0.5;

/// Dark-pixel centroid (row, col) of a `[H, W]` frame in [0, 1], or `None` when nothing is dark.
pub fn centroid(frame: &[f32], width: usize) -> Option<(f64, f64)> {
    let (mut n, mut r, mut c) = (0usize, 0.0, 0.0);
    for (i, &v) in frame.iter().enumerate() {
        if v < DARK {
            n += 1;
            r += (i / width) as f64;
            c += (i % width) as f64;
        }
    }
    (n > 0).then(|| (r / n as f64, c / n as f64))
}

/// The horizons at which long predictions are reported (eval's tables, training's long validation):
/// the paper's 120 steps and three stops on the way.
pub const HORIZON_STEPS: [usize; 4] = [10, 30, 60, 120];

/// Whether a predicted frame's object lies within `px` of the true frame's (`w` pixels wide): `None`
/// when the true frame shows no object (nothing to score); a vanished predicted object is a miss.
pub fn object_within(predicted: &[f32], truth: &[f32], w: usize, px: f64) -> Option<bool> {
    let b = centroid(truth, w)?;
    Some(centroid(predicted, w).is_some_and(|a| (a.0 - b.0).hypot(a.1 - b.1) <= px))
}
