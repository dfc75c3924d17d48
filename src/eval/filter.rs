//! Fitting a read-out's Kalman filter on a dataset split ([`crate::analysis::filter`]).

use crate::analysis::filter::{fit_transitions, ReadoutFilter, Transitions};
use crate::analysis::readout::r2_per_output;
use crate::analysis::Readout;
use crate::data::Dataset;
use crate::infer::Inference;
use anyhow::{bail, Context, Result};
use nalgebra::DMatrix;

/// Read-outs the filter's noise and R² are measured on: whole episodes, in order, until this many.
const FILTER_READOUTS: usize = 4000;

/// What the filter was measured to do on the episodes it was fitted on.
#[derive(Debug, Clone)]
pub struct FilterFit {
    pub filter: ReadoutFilter,
    /// R² of each output read off single encodings, on the same read-outs the filtered R² is of.
    pub raw_r2: Vec<f64>,
}

/// Fits the filter of `readout` (a linear one, of `model`) on `data`: `F, G, h` and `Q` on every
/// recorded transition of the read-out's outputs, `R` from the encodings of whole episodes (at
/// most about 4 000 states) against the recorded states, the gain from the filter's DARE.
pub fn fit_filter(model: &Inference, data: &Dataset, readout: &Readout) -> Result<FilterFit> {
    if readout.is_quadratic() {
        bail!("--filter needs a linear read-out (fit it without --quadratic)");
    }
    let (m, n, c) = (
        readout.outputs(),
        model.controls(),
        model.config.model.stack,
    );
    if n == 0 {
        bail!("--filter needs a model with controls: the filter predicts through the applied one");
    }
    let columns = &data.meta.system.states;
    let truth: Vec<_> = readout
        .truth(columns)
        .into_iter()
        .enumerate()
        .map(|(i, e)| {
            e.with_context(|| {
                format!(
                    "output '{}' ({}) is not a formula over {}'s state columns ({})",
                    readout.names[i],
                    readout.formula(i),
                    data.path.display(),
                    columns.join(", ")
                )
            })
        })
        .collect::<Result<_>>()?;
    let outputs_at = |e: usize, t: usize| -> Vec<f64> {
        let state = data.state(e, t);
        truth.iter().map(|x| x.eval(state)).collect()
    };
    let (mut s, mut u, mut next) = (Vec::new(), Vec::new(), Vec::new());
    for e in 0..data.episodes() {
        for t in 0..data.episode_len(e).saturating_sub(1) {
            s.extend(outputs_at(e, t));
            u.extend(data.control(e, t).iter().map(|&v| v as f64));
            next.extend(outputs_at(e, t + 1));
        }
    }
    if let Some(j) = s.iter().chain(&next).position(|v| !v.is_finite()) {
        bail!(
            "output '{}' is not finite on a recorded state of {}",
            readout.names[j % m],
            data.path.display()
        );
    }
    let Transitions { f, g, h, q } = fit_transitions(&s, &u, &next, m, n)?;

    // Read-outs along whole episodes, the first state of each at frame c − 1.
    let mut episodes = Vec::new();
    let mut count = 0;
    for e in 0..data.episodes() {
        let len = data.episode_len(e);
        if len < c + 1 {
            continue;
        }
        let mut states = Vec::with_capacity((len - c + 1) * model.state_len());
        for t in 0..=len - c {
            for j in 0..c {
                states.extend(data.frame_unit(e, t + j));
            }
        }
        let z = model.encode(&states)?.mean;
        let read = readout.apply_rows(&z);
        let truth: Vec<f64> = (c - 1..len).flat_map(|t| outputs_at(e, t)).collect();
        let controls: Vec<f64> = (c - 1..len)
            .flat_map(|t| {
                // The last frame's control may be unrecorded; it is never used.
                let t = t.min(len - 2);
                data.control(e, t).iter().map(|&v| v as f64)
            })
            .collect();
        count += len - c + 1;
        episodes.push((read, truth, controls));
        if count >= FILTER_READOUTS {
            break;
        }
    }
    if count < 2 * m {
        bail!(
            "{} has no episode of c + 1 = {} frames to measure the read-out's noise on",
            data.path.display(),
            c + 1
        );
    }
    // The read-out's error on the truth, and the part of it the control before each frame
    // explains (`D`, least squares over every read-out but an episode's first).
    let (mut errors, mut before) = (Vec::new(), Vec::new());
    for (read, truth, controls) in &episodes {
        for k in 1..read.len() / m {
            errors.extend((0..m).map(|i| read[k * m + i] - truth[k * m + i]));
            before.extend_from_slice(&controls[(k - 1) * n..k * n]);
        }
    }
    let rows = errors.len() / m;
    let e = DMatrix::from_row_slice(rows, m, &errors);
    let u = DMatrix::from_row_slice(rows, n, &before);
    let d = (u.transpose() * &u + DMatrix::identity(n, n) * 1e-9)
        .cholesky()
        .ok_or(crate::analysis::readout::Error::Singular)?
        .solve(&(u.transpose() * &e))
        .transpose();
    let e = e - &u * d.transpose();
    let r = e.transpose() * &e / rows as f64;
    let dare = crate::control::lqr::dare(&f.transpose(), &DMatrix::identity(m, m), &q, &r)
        .map_err(|e| anyhow::anyhow!("the filter's Riccati equation: {e}"))?;
    let gain = ReadoutFilter::gain_of(&dare.p, &r)?;
    let rows_of = |x: &DMatrix<f64>| x.transpose().iter().copied().collect::<Vec<_>>();
    let mut filter = ReadoutFilter {
        f: rows_of(&f),
        g: rows_of(&g),
        h: h.iter().copied().collect(),
        feedthrough: rows_of(&d),
        gain: rows_of(&gain),
        process_noise: rows_of(&q),
        readout_noise: rows_of(&r),
        r2: Vec::new(),
        transitions: s.len() / m,
        readouts: count,
    };
    let (mut raw, mut filtered, mut truth) = (Vec::new(), Vec::new(), Vec::new());
    for (read, t, controls) in &episodes {
        filtered.extend(filter.run(read, controls));
        raw.extend_from_slice(read);
        truth.extend_from_slice(t);
    }
    filter.r2 = r2_per_output(&filtered, &truth, m);
    filter.validate(m, n)?;
    Ok(FilterFit {
        raw_r2: r2_per_output(&raw, &truth, m),
        filter,
    })
}
