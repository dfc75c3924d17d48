//! Frame preprocessing shared by data collection and the daemon: grayscale, brighten, crop, resize.
//!
//! It takes any RGB frame (a 600×400 simulator render or a camera picture of another size), because the
//! crop band is given as fractions of the frame. The output is the model's input: one `u8` grayscale
//! plane of `height × width`, the same quantisation the datasets store.

use super::{Error, Result};
use serde::{Deserialize, Serialize};

/// The band of the frame that holds the motion, as fractions of the frame's height and width.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CropBand {
    pub top: f64,
    pub bottom: f64,
    pub left: f64,
    pub right: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Preprocess {
    /// Grayscale values above this (in [0, 1]) become 1.0 (the paper's 0.8).
    pub threshold: f32,
    pub crop: CropBand,
    /// Output size in pixels.
    pub height: usize,
    pub width: usize,
}

impl Preprocess {
    /// CartPole: rows 170..320 of the 400-row frame (track at row 299, cart rows 284..314, the pole's tip
    /// never above row 175 while |θ| < 12°), the full 600-px width, resized to 40×120. The band is 4:1;
    /// 40×120 keeps the 10-px pole 2 px wide and costs 4800 input pixels per frame.
    pub fn cartpole() -> Self {
        Self {
            threshold: 0.8,
            crop: CropBand {
                top: 170.0 / 400.0,
                bottom: 320.0 / 400.0,
                left: 0.0,
                right: 1.0,
            },
            height: 40,
            width: 120,
        }
    }

    /// MountainCar: rows 25..375 (the track's lowest point at row 367, the car's highest corner near row
    /// 36 at the left wall, the flag tip at row 20 is outside by choice), full width, resized to 64×64:
    /// the car stays about 4×3 px, enough to be located, at a training cost two CPU cores can carry.
    pub fn mountaincar() -> Self {
        Self {
            threshold: 0.8,
            crop: CropBand {
                top: 25.0 / 400.0,
                bottom: 375.0 / 400.0,
                left: 0.0,
                right: 1.0,
            },
            height: 64,
            width: 64,
        }
    }

    pub fn validate(&self) -> Result<()> {
        let c = &self.crop;
        let in_unit = |v: f64| (0.0..=1.0).contains(&v);
        if !(in_unit(c.top) && in_unit(c.bottom) && in_unit(c.left) && in_unit(c.right)) {
            return Err(Error::Preprocess(format!(
                "crop fractions must lie in [0, 1], got {c:?}"
            )));
        }
        if c.bottom <= c.top || c.right <= c.left {
            return Err(Error::Preprocess(format!("crop band is empty: {c:?}")));
        }
        if self.height == 0 || self.width == 0 || self.height > 4096 || self.width > 4096 {
            return Err(Error::Preprocess(format!(
                "output size {}x{} must be within 1..=4096",
                self.height, self.width
            )));
        }
        if !(0.0..=1.0).contains(&self.threshold) {
            return Err(Error::Preprocess(format!(
                "threshold {} must lie in [0, 1]",
                self.threshold
            )));
        }
        Ok(())
    }

    /// Grayscale (ITU-R 601 luma), brighten above the threshold, crop, area-resize; returns
    /// `height * width` bytes, row-major.
    pub fn apply(&self, frame: &image::RgbImage) -> Vec<u8> {
        let (fw, fh) = (frame.width() as usize, frame.height() as usize);
        let row0 = ((self.crop.top * fh as f64).round() as usize).min(fh.saturating_sub(1));
        let row1 = ((self.crop.bottom * fh as f64).round() as usize).clamp(row0 + 1, fh);
        let col0 = ((self.crop.left * fw as f64).round() as usize).min(fw.saturating_sub(1));
        let col1 = ((self.crop.right * fw as f64).round() as usize).clamp(col0 + 1, fw);
        let (cw, ch) = (col1 - col0, row1 - row0);
        let raw = frame.as_raw();
        let columns = area_weights(cw, self.width);
        let rows = area_weights(ch, self.height);
        // Gray and the horizontal pass one row at a time (a whole f32 plane of a camera-sized image
        // would be 4 bytes a pixel on top of the RGB), then the vertical pass.
        let mut gray = vec![0f32; cw];
        let mut half = vec![0f32; ch * self.width];
        for r in 0..ch {
            let src = &raw[((row0 + r) * fw + col0) * 3..((row0 + r) * fw + col1) * 3];
            for (dst, px) in gray.iter_mut().zip(src.chunks_exact(3)) {
                let y =
                    (0.299 * px[0] as f32 + 0.587 * px[1] as f32 + 0.114 * px[2] as f32) / 255.0;
                *dst = if y > self.threshold { 1.0 } else { y };
            }
            for (o, taps) in columns.iter().enumerate() {
                half[r * self.width + o] = taps.iter().map(|&(i, w)| gray[i] * w).sum();
            }
        }
        let mut out = vec![0u8; self.height * self.width];
        for (o, taps) in rows.iter().enumerate() {
            for c in 0..self.width {
                let v: f32 = taps
                    .iter()
                    .map(|&(i, w)| half[i * self.width + c] * w)
                    .sum();
                out[o * self.width + c] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        out
    }
}

/// For each of `dst` output cells, the source cells it overlaps and the overlap fractions (summing to 1).
fn area_weights(src: usize, dst: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|o| {
            let (a, b) = (o as f64 * scale, (o + 1) as f64 * scale);
            let mut taps = Vec::new();
            let mut i = a.floor() as usize;
            while (i as f64) < b && i < src {
                let overlap = (b.min(i as f64 + 1.0) - a.max(i as f64)).max(0.0);
                if overlap > 0.0 {
                    taps.push((i, (overlap / scale) as f32));
                }
                i += 1;
            }
            taps
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_weights_sum_to_one() {
        for (s, d) in [(600, 120), (350, 64), (7, 3), (3, 7)] {
            for taps in area_weights(s, d) {
                let sum: f32 = taps.iter().map(|t| t.1).sum();
                assert!((sum - 1.0).abs() < 1e-5, "{s}->{d}: {sum}");
            }
        }
    }

    #[test]
    fn white_frame_stays_white_and_threshold_applies() {
        let p = Preprocess::cartpole();
        let white = image::RgbImage::from_pixel(600, 400, image::Rgb([255, 255, 255]));
        assert!(p.apply(&white).iter().all(|&v| v == 255));
        // 0.85 gray is brightened to white, 0.5 gray is kept.
        let light = image::RgbImage::from_pixel(60, 40, image::Rgb([217, 217, 217]));
        assert!(p.apply(&light).iter().all(|&v| v == 255));
        let mid = image::RgbImage::from_pixel(60, 40, image::Rgb([128, 128, 128]));
        assert!(p.apply(&mid).iter().all(|&v| v == 128));
    }

    #[test]
    fn rejects_empty_band() {
        let mut p = Preprocess::mountaincar();
        p.crop.bottom = p.crop.top;
        assert!(p.validate().is_err());
    }
}
