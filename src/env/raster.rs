//! A small anti-aliased rasteriser for the two Gymnasium scenes.
//!
//! Coordinates are pygame's: integers name pixel centres, y grows upward while drawing and the image is
//! flipped at the end (Gymnasium draws y-up and flips with `pygame.transform.flip`). Filled shapes get
//! their edge pixels blended by area coverage, which is what pygame's `aapolygon`/`aacircle` outline
//! adds to `filled_polygon`/`filled_circle`.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rgb(pub u8, pub u8, pub u8);

/// Sub-samples per axis for edge pixels.
const SUPERSAMPLE: usize = 4;

pub struct Canvas {
    width: u32,
    height: u32,
    /// Row-major RGB, row 0 at y = 0 (the bottom after the flip).
    pixels: Vec<u8>,
}

impl Canvas {
    /// A white canvas.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            pixels: vec![255; (width * height * 3) as usize],
        }
    }

    /// The finished frame, flipped so that y points down as in any image.
    pub fn into_image(self) -> image::RgbImage {
        let row = (self.width * 3) as usize;
        let mut flipped = Vec::with_capacity(self.pixels.len());
        for r in self.pixels.chunks_exact(row).rev() {
            flipped.extend_from_slice(r);
        }
        image::RgbImage::from_raw(self.width, self.height, flipped).expect("buffer size matches")
    }

    fn blend(&mut self, x: i64, y: i64, color: Rgb, alpha: f64) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 || alpha <= 0.0 {
            return;
        }
        let i = ((y as u32 * self.width + x as u32) * 3) as usize;
        let a = alpha.min(1.0);
        for (k, c) in [color.0, color.1, color.2].into_iter().enumerate() {
            let old = self.pixels[i + k] as f64;
            self.pixels[i + k] = (old + (c as f64 - old) * a).round() as u8;
        }
    }

    /// Pixels `x1..=x2` of row `y`, no anti-aliasing (pygame `gfxdraw.hline`).
    pub fn hline(&mut self, x1: i64, x2: i64, y: i64, color: Rgb) {
        for x in x1.min(x2)..=x1.max(x2) {
            self.blend(x, y, color, 1.0);
        }
    }

    /// Pixels `y1..=y2` of column `x` (pygame `gfxdraw.vline`).
    pub fn vline(&mut self, x: i64, y1: i64, y2: i64, color: Rgb) {
        for y in y1.min(y2)..=y1.max(y2) {
            self.blend(x, y, color, 1.0);
        }
    }

    /// Fills a convex polygon (vertices in either winding) with anti-aliased edges.
    pub fn fill_convex_polygon(&mut self, vertices: &[(f64, f64)], color: Rgb) {
        // Pixel (i, j) covers [i-0.5, i+0.5) x [j-0.5, j+0.5) in pygame's centre coordinates.
        let area: f64 = (0..vertices.len())
            .map(|i| {
                let (a, b) = (vertices[i], vertices[(i + 1) % vertices.len()]);
                a.0 * b.1 - b.0 * a.1
            })
            .sum();
        let sign = if area >= 0.0 { 1.0 } else { -1.0 };
        // Edges as normalised half-planes n·p + d >= 0 for the inside.
        let edges: Vec<(f64, f64, f64)> = (0..vertices.len())
            .filter_map(|i| {
                let (a, b) = (vertices[i], vertices[(i + 1) % vertices.len()]);
                let (dx, dy) = (b.0 - a.0, b.1 - a.1);
                let len = dx.hypot(dy);
                (len > 0.0).then(|| {
                    let (nx, ny) = (-dy * sign / len, dx * sign / len);
                    (nx, ny, -(nx * a.0 + ny * a.1))
                })
            })
            .collect();
        let inside = |x: f64, y: f64| edges.iter().all(|&(nx, ny, d)| nx * x + ny * y + d >= 0.0);
        let signed_distance = |x: f64, y: f64| {
            edges
                .iter()
                .map(|&(nx, ny, d)| nx * x + ny * y + d)
                .fold(f64::INFINITY, f64::min)
        };
        self.fill_by_coverage(vertices.iter().copied(), color, signed_distance, inside);
    }

    /// Fills a disc of radius `r` around the pixel centre (cx, cy), anti-aliased.
    pub fn fill_circle(&mut self, cx: f64, cy: f64, r: f64, color: Rgb) {
        // pygame fills the pixels whose centres lie within r: the covered area reaches r + 0.5.
        let radius = r + 0.5;
        let signed_distance = |x: f64, y: f64| radius - (x - cx).hypot(y - cy);
        let inside = |x: f64, y: f64| (x - cx).hypot(y - cy) <= radius;
        let corners = [(cx - radius, cy - radius), (cx + radius, cy + radius)];
        self.fill_by_coverage(corners.into_iter(), color, signed_distance, inside);
    }

    /// Shared scan of a shape's bounding box: interior pixels get full colour, pixels within a
    /// half-diagonal of the edge get their sub-sampled coverage.
    fn fill_by_coverage(
        &mut self,
        bounds: impl Iterator<Item = (f64, f64)>,
        color: Rgb,
        signed_distance: impl Fn(f64, f64) -> f64,
        inside: impl Fn(f64, f64) -> bool,
    ) {
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (x, y) in bounds {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
        let clamp_x = |v: f64| v.clamp(-1.0, self.width as f64) as i64;
        let clamp_y = |v: f64| v.clamp(-1.0, self.height as f64) as i64;
        let (px0, px1) = (clamp_x(x0.floor() - 1.0), clamp_x(x1.ceil() + 1.0));
        let (py0, py1) = (clamp_y(y0.floor() - 1.0), clamp_y(y1.ceil() + 1.0));
        const HALF_DIAGONAL: f64 = std::f64::consts::FRAC_1_SQRT_2;
        let step = 1.0 / SUPERSAMPLE as f64;
        for py in py0..=py1 {
            for px in px0..=px1 {
                let (x, y) = (px as f64, py as f64);
                let d = signed_distance(x, y);
                let coverage = if d >= HALF_DIAGONAL {
                    1.0
                } else if d <= -HALF_DIAGONAL {
                    0.0
                } else {
                    let mut hits = 0;
                    for sy in 0..SUPERSAMPLE {
                        for sx in 0..SUPERSAMPLE {
                            let ox = x - 0.5 + (sx as f64 + 0.5) * step;
                            let oy = y - 0.5 + (sy as f64 + 0.5) * step;
                            hits += inside(ox, oy) as usize;
                        }
                    }
                    hits as f64 / (SUPERSAMPLE * SUPERSAMPLE) as f64
                };
                self.blend(px, py, color, coverage);
            }
        }
    }

    /// Connected anti-aliased 1-pixel lines through `points` (pygame `draw.aalines`, Wu's algorithm).
    pub fn aa_polyline(&mut self, points: &[(f64, f64)], color: Rgb) {
        for pair in points.windows(2) {
            self.aa_line(pair[0], pair[1], color);
        }
    }

    fn aa_line(&mut self, (mut x0, mut y0): (f64, f64), (mut x1, mut y1): (f64, f64), color: Rgb) {
        let steep = (y1 - y0).abs() > (x1 - x0).abs();
        if steep {
            std::mem::swap(&mut x0, &mut y0);
            std::mem::swap(&mut x1, &mut y1);
        }
        if x0 > x1 {
            std::mem::swap(&mut x0, &mut x1);
            std::mem::swap(&mut y0, &mut y1);
        }
        let gradient = if x1 == x0 { 1.0 } else { (y1 - y0) / (x1 - x0) };
        let mut plot = |x: i64, y: i64, a: f64| {
            if steep {
                self.blend(y, x, color, a)
            } else {
                self.blend(x, y, color, a)
            }
        };
        let (xs, xe) = (x0.round() as i64, x1.round() as i64);
        for x in xs..=xe {
            let y = y0 + gradient * (x as f64 - x0);
            let base = y.floor();
            let frac = y - base;
            plot(x, base as i64, 1.0 - frac);
            plot(x, base as i64 + 1, frac);
        }
    }
}
