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
