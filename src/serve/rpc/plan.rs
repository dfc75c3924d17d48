//! Plan: a control sequence for a task from a start, by LQR, CEM or MPC on the latent system.

use super::predict::start_latent;
use crate::control::{Planner, RegulatorCache};
use crate::infer::Inference;
use crate::serve::convert::PlanCommand;
use crate::serve::engine::CancelToken;
use crate::serve::error::Result;
use crate::serve::images::DecodeLimits;
use crate::wire::{self, pb};
use std::sync::Arc;

/// A plan's controls `[h, n]` and predicted read-outs `[h + 1, m]` as wire tensors.
pub(crate) fn plan_tensors(
    model: &Inference,
    planner: &Planner,
    plan: &crate::control::Plan,
) -> (pb::Tensor, pb::Tensor) {
    let (h, n) = (planner.task().horizon, model.controls());
    let m = model.readout.as_ref().map_or(0, |r| r.outputs());
    (
        wire::tensor(&[h, n], &plan.controls),
        wire::tensor_f64(&[h + 1, m], &plan.readouts),
    )
}

/// The task read-out `[lead..., m]` of latents `[lead..., L]`, when the model has one.
pub(crate) fn readouts(model: &Inference, latents: &[f32], lead: &[usize]) -> Option<pb::Tensor> {
    let r = model.readout.as_ref()?;
    let mut shape = lead.to_vec();
    shape.push(r.outputs());
    Some(wire::tensor_f64(&shape, &r.apply_rows(latents)))
}

/// The pool job of a Plan: start latent, then the planner.
pub(crate) fn plan_job(
    model: &Arc<Inference>,
    regulators: &RegulatorCache,
    decode: &DecodeLimits,
    cmd: PlanCommand,
    token: &CancelToken,
) -> Result<pb::PlanResponse> {
    let z0 = start_latent(model, decode, cmd.start, token)?;
    let mut planner = Planner::with_cache(model.clone(), cmd.task, cmd.method, Some(regulators))?;
    if let Some(warm) = &cmd.warm_start {
        planner.warm_start(warm)?;
    }
    let plan = planner.plan(&z0)?;
    let (l, n) = (model.latent(), model.controls());
    let (controls, readouts) = plan_tensors(model, &planner, &plan);
    let reg = planner.regulator();
    Ok(pb::PlanResponse {
        controls: Some(controls),
        readouts: Some(readouts),
        cost: plan.cost,
        latent: Some(wire::tensor(&[l], &z0)),
        // nalgebra is column-major: the transpose's storage is K row-major.
        gain: reg.map(|r| wire::tensor_f64(&[n, l], r.k.transpose().as_slice())),
        z_star: reg.map(|r| wire::tensor_f64(&[l], r.z_star.as_slice())),
        u_star: reg.map(|r| wire::tensor_f64(&[n], r.u_star.as_slice())),
    })
}
