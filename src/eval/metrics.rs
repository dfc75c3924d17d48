//! What evaluation scores per step: per-window values gathered into curves (mean, spread, median),
//! and the object metrics of a predicted frame.

use serde::Serialize;

/// Per-step mean, standard deviation and median over windows.
#[derive(Debug, Clone, Serialize)]
pub struct Curve {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Infinite values (a vanished object's distance) sort last; JSON writes ±∞ as null.
    pub median: Vec<f64>,
    /// Windows that contributed at each step (centroids can be missing).
    pub count: Vec<usize>,
}

/// Every window's value at each step.
#[derive(Default, Clone)]
pub struct Accumulator {
    values: Vec<Vec<f64>>,
}

impl Accumulator {
    pub fn add(&mut self, step: usize, v: f64) {
        if self.values.len() <= step {
            self.values.resize(step + 1, Vec::new());
        }
        self.values[step].push(v);
    }

    pub fn curve(&self, steps: usize) -> Curve {
        let mut c = Curve {
            mean: vec![f64::NAN; steps],
            std: vec![f64::NAN; steps],
            median: vec![f64::NAN; steps],
            count: vec![0; steps],
        };
        for (s, values) in self.values.iter().enumerate().take(steps) {
            let n = values.len();
            if n == 0 {
                continue;
            }
            let m = values.iter().sum::<f64>() / n as f64;
            c.mean[s] = m;
            c.std[s] = (values.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / n as f64).sqrt();
            let mut sorted = values.clone();
            sorted.sort_by(f64::total_cmp);
            c.median[s] = if n % 2 == 1 || sorted[n / 2].is_infinite() {
                sorted[n / 2]
            } else {
                (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0
            };
            c.count[s] = n;
        }
        c
    }
}

/// The share-of-windows thresholds of the object metric, in pixels.
pub const WITHIN_PX: [f64; 2] = [3.0, 1.0];

/// Records the object metrics of one predicted frame against the true object position: the error
/// where both are found, the distance with a vanished object counted as infinitely far, and whether
/// it lies within each of [`WITHIN_PX`] (a vanished object is a miss). Frames without a true object
/// score nothing.
pub fn object_metrics(
    predicted: Option<(f64, f64)>,
    truth: Option<(f64, f64)>,
    mut record: impl FnMut(&str, f64),
) {
    let Some(b) = truth else {
        return;
    };
    let distance = match predicted {
        Some(a) => {
            let d = (a.0 - b.0).hypot(a.1 - b.1);
            record("centroid_error_px", d);
            d
        }
        None => f64::INFINITY,
    };
    record("centroid_missing", f64::from(predicted.is_none()));
    record("centroid_distance_px", distance);
    for px in WITHIN_PX {
        record(&format!("within_{px}px"), f64::from(distance <= px));
    }
}

/// Mean absolute difference of two equally long slices.
pub fn mae(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() as f64)
        .sum::<f64>()
        / a.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn scored(predicted: Option<(f64, f64)>, truth: Option<(f64, f64)>) -> BTreeMap<String, f64> {
        let mut out = BTreeMap::new();
        object_metrics(predicted, truth, |m, v| {
            out.insert(m.to_string(), v);
        });
        out
    }

    #[test]
    fn a_vanished_object_is_a_miss_and_infinitely_far() {
        let near = scored(Some((10.0, 10.0)), Some((10.0, 12.0)));
        assert_eq!(near["within_3px"], 1.0);
        assert_eq!(near["within_1px"], 0.0);
        assert_eq!(near["centroid_error_px"], 2.0);
        assert_eq!(near["centroid_missing"], 0.0);
        let gone = scored(None, Some((10.0, 12.0)));
        assert_eq!(gone["within_3px"], 0.0);
        assert_eq!(gone["centroid_distance_px"], f64::INFINITY);
        assert!(!gone.contains_key("centroid_error_px"));
        assert_eq!(gone["centroid_missing"], 1.0);
        assert!(scored(Some((1.0, 1.0)), None).is_empty());
    }

    #[test]
    fn medians_put_infinities_last() {
        let mut acc = Accumulator::default();
        for v in [1.0, f64::INFINITY, 3.0] {
            acc.add(0, v);
        }
        for v in [2.0, f64::INFINITY, f64::INFINITY, 0.0] {
            acc.add(1, v);
        }
        let c = acc.curve(2);
        assert_eq!(c.median, vec![3.0, f64::INFINITY]);
        assert_eq!(c.count, vec![3, 4]);
    }
}
