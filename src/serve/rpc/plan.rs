//! Plan: a control sequence for a task from a start, by LQR, CEM or MPC on the latent system.

use super::predict::start_latent;
use crate::control::{Plan, Planner, Regulator, RegulatorCache};
use crate::infer::Inference;
use crate::serve::command::PlanCommand;
use crate::serve::engine::CancelToken;
use crate::serve::error::Result;
use crate::serve::images::DecodeLimits;
use crate::wire::{self, pb};
use std::sync::Arc;

/// What a Plan computed: the plan from the start latent `z0` and, for a quadratic task, the LQR
/// solution behind it.
pub(crate) struct Planned {
    plan: Plan,
    z0: Vec<f32>,
    horizon: usize,
    controls: usize,
    regulator: Option<Arc<Regulator>>,
}

impl Planned {
    pub fn into_wire(self) -> pb::PlanResponse {
        let (l, n) = (self.z0.len(), self.controls);
        let (controls, readouts) = plan_into_wire(&self.plan, self.horizon, n);
        let reg = self.regulator.as_deref();
        pb::PlanResponse {
            controls: Some(controls),
            readouts: Some(readouts),
            cost: self.plan.cost,
            latent: Some(wire::tensor_owned(&[l], self.z0)),
            // nalgebra is column-major: the transpose's storage is K row-major.
            gain: reg.map(|r| wire::tensor_f64(&[n, l], r.k.transpose().as_slice())),
            z_star: reg.map(|r| wire::tensor_f64(&[l], r.z_star.as_slice())),
            u_star: reg.map(|r| wire::tensor_f64(&[n], r.u_star.as_slice())),
        }
    }
}

/// A plan's controls `[h, n]` and predicted read-outs `[h + 1, m]` on the wire.
pub(crate) fn plan_into_wire(plan: &Plan, h: usize, n: usize) -> (pb::Tensor, pb::Tensor) {
    let m = plan.readouts.len() / (h + 1);
    (
        wire::tensor(&[h, n], &plan.controls),
        wire::tensor_f64(&[h + 1, m], &plan.readouts),
    )
}

/// The pool job of a Plan: start latent, then the planner.
pub(crate) fn plan_job(
    model: &Arc<Inference>,
    regulators: &RegulatorCache,
    decode: &DecodeLimits,
    cmd: PlanCommand,
    token: &CancelToken,
) -> Result<Planned> {
    let z0 = start_latent(model, decode, cmd.start, token)?;
    let mut planner = Planner::with_cache(model.clone(), cmd.task, cmd.method, Some(regulators))?;
    if let Some(warm) = &cmd.warm_start {
        planner.warm_start(warm)?;
    }
    let plan = planner.plan(&z0)?;
    Ok(Planned {
        plan,
        z0,
        horizon: planner.task().horizon,
        controls: model.controls(),
        regulator: planner.regulator().cloned(),
    })
}
