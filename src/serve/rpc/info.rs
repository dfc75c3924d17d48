//! GetModelInfo and ListModels (what a reply says of a served model), GetEigenvalues,
//! GetControllability and GetSystemMatrices (the learned system's facts).

use crate::infer::Inference;
use crate::serve::repository::Served;
use crate::serve::service::CknetService;
use crate::wire::{self, pb};

impl CknetService {
    /// What a reply says of one served model.
    pub(crate) fn model_info(&self, served: &Served) -> pb::ModelInfo {
        let c = &served.model.config;
        let m = &c.model;
        let p = &served.model.provenance;
        pb::ModelInfo {
            name: c.name.clone(),
            server_version: env!("CARGO_PKG_VERSION").into(),
            env: m
                .system
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default(),
            latent_dim: m.latent as u32,
            control_dim: m.controls as u32,
            input_shape: vec![m.stack as u32, m.height as u32, m.width as u32],
            output_channels: m.out_channels as u32,
            dt: m.dt,
            encoder: format!("{:?}", m.encoder).to_lowercase(),
            preprocessing: m.preprocess.map(|pre| pb::Preprocessing {
                threshold: pre.threshold,
                crop_top: pre.crop.top,
                crop_bottom: pre.crop.bottom,
                crop_left: pre.crop.left,
                crop_right: pre.crop.right,
                height: pre.height as u32,
                width: pre.width as u32,
            }),
            provenance: Some(pb::Provenance {
                dataset_id: p.dataset_id.clone().unwrap_or_default(),
                steps: p.steps as u64,
                val_loss: p.val_loss,
                created_unix: p.created_unix,
                wall_seconds: p.wall_seconds,
                cknet_version: p.cknet_version.clone(),
            }),
            limits: Some(pb::Limits {
                max_horizon: self.limits.max_horizon as u32,
                max_candidates: self.limits.max_candidates as u32,
                max_batch: self.limits.max_batch as u32,
                max_message_bytes: self.limits.max_message_bytes as u64,
                max_concurrent_requests: self.limits.queue as u32,
                max_control_streams: self.limits.max_control_streams as u32,
            }),
            parameters: served.model.parameters as u64,
            readout: served.model.readout.as_ref().map(|r| pb::Readout {
                names: r.names.clone(),
                r2: r.r2.clone(),
                c: Some(wire::tensor_f64(&[r.outputs(), r.latent], &r.c)),
                d: Some(wire::tensor_f64(&[r.outputs()], &r.d)),
                formulas: r.formulas.clone(),
                calibration: r.calibration.clone(),
                filtered_r2: r.filter.as_ref().map_or_else(Vec::new, |f| f.r2.clone()),
                quadratic: r.quadratic.as_ref().map(|q| pb::QuadraticReadout {
                    c: Some(wire::tensor_f64(&[r.outputs(), r.latent], &q.c)),
                    d: Some(wire::tensor_f64(&[r.outputs()], &q.d)),
                    q: Some(wire::tensor_f64(
                        &[r.outputs(), crate::analysis::readout::triangle(r.latent)],
                        &q.q,
                    )),
                    r2: q.r2.clone(),
                }),
            }),
            model: served.name.clone(),
            sha256: served.sha256.clone(),
            is_default: served.name == self.models.default_name(),
            loaded_unix: served.loaded_unix,
            precision: served.precision.to_string(),
            precision_reason: served.precision_reason.clone(),
            system: m.system.as_ref().map(|s| pb::SystemDescription {
                name: s.name.clone(),
                controls: s
                    .controls
                    .iter()
                    .map(|c| pb::ControlChannel {
                        name: c.name.clone(),
                        low: c.low,
                        high: c.high,
                    })
                    .collect(),
                states: s.states.clone(),
            }),
            default_task: served
                .model
                .default_task()
                .map(|t| (t, t.cem.over(Default::default())))
                .map(|(t, cem)| pb::DefaultTask {
                    goal: Some(wire::goal(&t.goal)),
                    q: t.goal.q.clone(),
                    r: t.goal.r,
                    horizon: t.horizon as u32,
                    method: wire::plan_method(t.planner()) as i32,
                    terminal_cost: t.terminal_cost(),
                    candidates: cem.candidates as u32,
                    iterations: cem.iterations as u32,
                    init_std: cem.init_std,
                }),
        }
    }
}

/// The eigenvalues of A (with its eigenvectors if asked) and the frame period.
pub fn eigenvalues(model: &Inference, with_vectors: bool) -> pb::GetEigenvaluesResponse {
    let eigenvalues = model
        .facts
        .eigenvalues
        .iter()
        .zip(&model.facts.eigenvectors)
        .map(|(e, v)| pb::Eigenvalue {
            re: e.re,
            im: e.im,
            magnitude: e.magnitude,
            angle: e.angle,
            continuous_re: e.continuous_re,
            continuous_im: e.continuous_im,
            eigenvector_re: if with_vectors {
                v.iter().map(|c| c.re).collect()
            } else {
                vec![]
            },
            eigenvector_im: if with_vectors {
                v.iter().map(|c| c.im).collect()
            } else {
                vec![]
            },
        })
        .collect();
    pb::GetEigenvaluesResponse {
        eigenvalues,
        dt: model.config.model.dt,
    }
}

/// The Kalman rank, its singular values and the PBH test of (A, B).
pub fn controllability(model: &Inference) -> pb::GetControllabilityResponse {
    let c = &model.facts.controllability;
    pb::GetControllabilityResponse {
        dim: c.dim as u32,
        kalman_rank: c.kalman_rank as u32,
        tolerance: c.tolerance,
        singular_values: c.singular_values.clone(),
        condition_number: c.condition_number,
        pbh: c
            .pbh
            .iter()
            .map(|m| pb::PbhMode {
                re: m.eigenvalue.0,
                im: m.eigenvalue.1,
                relative_margin: m.relative_margin,
                controllable: m.controllable,
            })
            .collect(),
        controllable: c.pbh_controllable,
    }
}

/// A `[L, L]` and B `[L, n]`, row-major, and the frame period.
pub fn system_matrices(model: &Inference) -> pb::GetSystemMatricesResponse {
    let (l, n) = (model.latent(), model.controls());
    pb::GetSystemMatricesResponse {
        a: Some(wire::tensor(&[l, l], model.system.a())),
        b: Some(wire::tensor(&[l, n], model.system.b())),
        dt: model.config.model.dt,
    }
}
