//! The `cknet.v1.Cknet` service. Each handler is an adapter: `convert` builds a typed command from the
//! request (every bad field is `INVALID_ARGUMENT` naming it), a job on the compute pool runs it through
//! the inference core and builds the reply, and [`Call::finish`] logs and maps the result once.

use super::budget::CallBytes;
use super::call::Call;
use super::convert::{
    self, DecodeCommand, EncodeCommand, PlanCommand, PredictCommand, Rollout, Start,
};
use super::engine::{CancelToken, Pool};
use super::error::{Result, ServeError};
use super::images::DecodeLimits;
use super::metrics::Metrics;
use super::repository::{Repository, Served};
use super::Limits;
use crate::control::episode::PlaneStack;
use crate::control::{Planner, RegulatorCache};
use crate::infer::Inference;
use crate::wire;
use crate::wire::pb;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

/// Candidate-steps of a latent-only Predict answered on the async runtime (64 candidates × 128 steps;
/// 64 × 120 takes about 0.25 ms).
const INLINE_ROLLOUT_STEPS: usize = 64 * 128;
/// How long a PredictStream chunk may wait for the client to read it before the stream is ended.
const STREAM_SEND_TIMEOUT: Duration = Duration::from_secs(10);

pub struct CknetService {
    pub models: Arc<Repository>,
    pub pool: Arc<Pool>,
    pub limits: Limits,
    /// Per-request and process-wide limits on decoding images.
    pub decode: Arc<DecodeLimits>,
    pub metrics: Arc<Metrics>,
}

impl CknetService {
    pub fn new(
        models: Arc<Repository>,
        pool: Arc<Pool>,
        limits: Limits,
        metrics: Arc<Metrics>,
    ) -> Self {
        Self {
            metrics,
            models,
            pool,
            limits,
            decode: Arc::new(DecodeLimits::new(
                limits.decode_budget_bytes,
                limits.max_request_pixels,
            )),
        }
    }

    /// What a reply says of one served model.
    fn model_info(&self, served: &Served) -> pb::ModelInfo {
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
            }),
            parameters: served.model.parameters as u64,
            readout: served.model.readout.as_ref().map(|r| pb::Readout {
                names: r.names.clone(),
                r2: r.r2.clone(),
                c: Some(wire::tensor_f64(&[r.outputs(), r.latent], &r.c)),
                d: Some(wire::tensor_f64(&[r.outputs()], &r.d)),
                formulas: r.formulas.clone(),
            }),
            model: served.name.clone(),
            sha256: served.sha256.clone(),
            is_default: served.name == self.models.default_name(),
            loaded_unix: served.loaded_unix,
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
            default_task: served.model.default_task().map(|t| pb::DefaultTask {
                goal: Some(pb::Goal {
                    target: t.goal.target.clone(),
                    cost: String::new(),
                    linear: t.goal.linear.clone(),
                }),
                q: t.goal.q.clone(),
                r: t.goal.r,
                horizon: t.horizon as u32,
                method: match t.planner() {
                    crate::goal::PlannerKind::Lqr => pb::PlanMethod::Lqr,
                    crate::goal::PlannerKind::Cem => pb::PlanMethod::Cem,
                    crate::goal::PlannerKind::Mpc => pb::PlanMethod::Mpc,
                } as i32,
            }),
        }
    }

    /// An Encode of `served` (what the Encode handler and OIP's ModelInfer run).
    pub async fn encode_reply(
        &self,
        served: &Served,
        req: &pb::EncodeRequest,
        deadline: Option<Instant>,
    ) -> Result<pb::EncodeResponse> {
        let cmd = convert::encode_command(req, &served.shape, &self.limits)?;
        let (model, decode) = (served.model.clone(), self.decode.clone());
        self.pool
            .run_in(cmd.states.lane(), deadline, move |token| {
                encode_job(&model, &decode, cmd, token)
            })
            .await
    }

    /// A Predict of `served` (what the Predict handler and OIP's ModelInfer run); its reply is
    /// reserved against the request-bytes budget (`bytes`) before anything is computed.
    pub async fn predict_reply(
        &self,
        served: &Served,
        req: &pb::PredictRequest,
        deadline: Option<Instant>,
        bytes: Option<&CallBytes>,
    ) -> Result<pb::PredictResponse> {
        let PredictCommand { start, rollout } =
            convert::predict_command(req, &served.shape, &self.limits)?;
        let reply_bytes = convert::predict_reply_bytes(&rollout, &served.shape);
        if reply_bytes > self.limits.max_message_bytes {
            return Err(ServeError::invalid(
                "horizon",
                format!(
                    "the reply would take at least {:.1} MiB, above the message limit of {:.1} MiB; \
                     ask for fewer candidates, steps or frames, or use PredictStream",
                    reply_bytes as f64 / (1 << 20) as f64,
                    self.limits.max_message_bytes as f64 / (1 << 20) as f64
                ),
            ));
        }
        if let Some(bytes) = bytes {
            bytes.reserve(reply_bytes)?;
        }
        let model = served.model.clone();
        match start {
            // Small latent-only predictions are microseconds of work: answer on this thread and skip
            // the hop to the pool. Large ones (up to 1024 × 1000 steps) go to the pool, so that no
            // request holds an async worker for milliseconds.
            Start::Latent(z0)
                if rollout.frame_steps.is_empty()
                    && rollout.candidates * rollout.horizon <= INLINE_ROLLOUT_STEPS =>
            {
                predict_reply(&model, &rollout, &z0, &CancelToken::new(deadline))
            }
            start => {
                let cmd = PredictCommand { start, rollout };
                let lane = cmd.start.lane();
                let decode = self.decode.clone();
                self.pool
                    .run_in(lane, deadline, move |token| {
                        predict_job(&model, &decode, cmd, token)
                    })
                    .await
            }
        }
    }

    /// Holds what a PredictStream may buffer (its trajectories and the chunks in flight) against the
    /// request-bytes budget; a stream that could never fit is `INVALID_ARGUMENT`.
    fn hold_stream_bytes(
        &self,
        rollout: &Rollout,
        shape: &convert::ModelShape,
        bytes: Option<&CallBytes>,
    ) -> Result<()> {
        let held = convert::predict_stream_bytes(rollout, shape);
        let budget = self.limits.request_budget();
        if held > budget {
            let mib = |b: usize| b as f64 / (1 << 20) as f64;
            return Err(ServeError::invalid(
                "horizon",
                format!(
                    "the stream would hold {:.1} MiB (its latent trajectories and {} chunks in \
                     flight), more than the request-bytes budget of {:.1} MiB; ask for fewer \
                     candidates, steps or chunk_steps",
                    mib(held),
                    convert::STREAM_CHUNKS_HELD,
                    mib(budget)
                ),
            ));
        }
        match bytes {
            Some(bytes) => bytes.hold(held),
            None => Ok(()),
        }
    }
}

/// Parses `grpc-timeout` (e.g. `200m`, `5S`) into a deadline; one too far to represent is none.
pub fn deadline<T>(req: &Request<T>) -> Option<Instant> {
    let raw = req.metadata().get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = raw.split_at(raw.len().checked_sub(1)?);
    let value: u64 = digits.parse().ok()?;
    let d = match unit {
        "H" => Duration::from_secs(value.checked_mul(3600)?),
        "M" => Duration::from_secs(value.checked_mul(60)?),
        "S" => Duration::from_secs(value),
        "m" => Duration::from_millis(value),
        "u" => Duration::from_micros(value),
        "n" => Duration::from_nanos(value),
        _ => return None,
    };
    Instant::now().checked_add(d)
}

/// The pool job of an Encode: resolve the states (decoding images), encode, build the reply.
fn encode_job(
    model: &Inference,
    decode: &DecodeLimits,
    cmd: EncodeCommand,
    token: &CancelToken,
) -> Result<pb::EncodeResponse> {
    let (n, l) = (cmd.states.count, model.latent());
    let states = cmd.states.resolve(decode, &|| token.stopped())?;
    let enc = model.encode(&states).map_err(|e| token.explain(e))?;
    convert::finite_result(&enc.mean, "frames")?;
    Ok(pb::EncodeResponse {
        readout: readouts(model, &enc.mean, &[n]),
        latent: Some(wire::tensor_owned(&[n, l], enc.mean)),
        log_variance: enc.log_variance.map(|v| wire::tensor_owned(&[n, l], v)),
    })
}

/// The pool job of a Decode: decode, encode the frames in the requested format.
fn decode_job(
    model: &Inference,
    cmd: DecodeCommand,
    token: &CancelToken,
) -> Result<pb::DecodeResponse> {
    let values = model
        .decode(&cmd.latents, &|| token.stopped())
        .map_err(|e| token.explain(e))?;
    convert::finite_result(&values, "latent")?;
    let m = &model.config.model;
    Ok(pb::DecodeResponse {
        frames: Some(convert::decoded_frames(
            cmd.format,
            &[cmd.count, m.out_channels, m.height, m.width],
            values,
        )),
    })
}

/// The start latent of a prediction (encoding its state if it has one).
fn start_latent(
    model: &Inference,
    decode: &DecodeLimits,
    start: Start,
    token: &CancelToken,
) -> Result<Vec<f32>> {
    match start {
        Start::Latent(z) => Ok(z),
        Start::States(states) => {
            let states = states.resolve(decode, &|| token.stopped())?;
            Ok(model.encode(&states).map_err(|e| token.explain(e))?.mean)
        }
    }
}

/// The latent trajectories `[K, h + 1, L]` of a rollout from `z0`.
fn trajectories(model: &Inference, rollout: &Rollout, z0: &[f32]) -> Result<Vec<f32>> {
    Ok(model.predict(z0, &rollout.controls, rollout.candidates, rollout.horizon)?)
}

/// The pool job of a Predict: start latent, rollout, decoded frames of the selected steps.
fn predict_job(
    model: &Inference,
    decode: &DecodeLimits,
    cmd: PredictCommand,
    token: &CancelToken,
) -> Result<pb::PredictResponse> {
    let z0 = start_latent(model, decode, cmd.start, token)?;
    predict_reply(model, &cmd.rollout, &z0, token)
}

/// Rollout and selected frames from a known start latent.
fn predict_reply(
    model: &Inference,
    rollout: &Rollout,
    z0: &[f32],
    token: &CancelToken,
) -> Result<pb::PredictResponse> {
    if rollout.frame_steps.is_empty() && rollout.latents != pb::LatentSelection::All {
        return condensed_reply(model, rollout, z0);
    }
    let latents = trajectories(model, rollout, z0)?;
    convert::finite_trajectories(&latents, rollout.candidates, model.latent(), "latent")?;
    let frames = decode_steps(model, rollout, &latents, &rollout.frame_steps, token)?;
    let lead = [rollout.candidates, rollout.horizon + 1];
    Ok(pb::PredictResponse {
        readouts: rollout
            .readouts
            .then(|| readouts(model, &latents, &lead))
            .flatten(),
        latents: selected_latents(model, rollout, latents),
        frame_steps: rollout.frame_steps.iter().map(|&s| s as u32).collect(),
        frames,
    })
}

/// The reply of a Predict without frames that returns at most each candidate's last latent (`LAST`,
/// `NONE`), and the read-outs if asked: no trajectory is rolled out, the last states and read-outs
/// come from MPC's condensed form ([`Inference::condensed`], built once for both).
fn condensed_reply(
    model: &Inference,
    rollout: &Rollout,
    z0: &[f32],
) -> Result<pb::PredictResponse> {
    let (k, h, l) = (rollout.candidates, rollout.horizon, model.latent());
    model.check_controls(k, &rollout.controls, h)?;
    let condensed = model.condensed(z0, h, rollout.readouts)?;
    let latents = match rollout.latents {
        pb::LatentSelection::Last => {
            let last = condensed.last(&rollout.controls, k);
            convert::finite_trajectories(&last, k, l, "latent")?;
            Some(wire::tensor_as(rollout.latent_dtype, &[k, 1, l], last))
        }
        _ => None,
    };
    let readouts = match condensed.outputs(&rollout.controls, k) {
        Some(y) => {
            convert::finite_result(&y, "readouts")?;
            let m = y.len() / (k * (h + 1));
            Some(wire::tensor_owned(&[k, h + 1, m], y))
        }
        None => None,
    };
    Ok(pb::PredictResponse {
        latents,
        readouts,
        ..Default::default()
    })
}

/// The reply's latents of trajectories `[K, h + 1, L]`, as `rollout.latents` selects.
fn selected_latents(
    model: &Inference,
    rollout: &Rollout,
    trajectories: Vec<f32>,
) -> Option<pb::Tensor> {
    let (k, l) = (rollout.candidates, model.latent());
    let (steps, values) = match rollout.latents {
        pb::LatentSelection::None => return None,
        pb::LatentSelection::Last => (
            1,
            crate::model::koopman::last_states(&trajectories, l, rollout.horizon),
        ),
        pb::LatentSelection::All | pb::LatentSelection::Unspecified => {
            (rollout.horizon + 1, trajectories)
        }
    };
    Some(wire::tensor_as(
        rollout.latent_dtype,
        &[k, steps, l],
        values,
    ))
}

/// A plan's controls `[h, n]` and predicted read-outs `[h + 1, m]` as wire tensors.
fn plan_tensors(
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
fn readouts(model: &Inference, latents: &[f32], lead: &[usize]) -> Option<pb::Tensor> {
    let r = model.readout.as_ref()?;
    let mut shape = lead.to_vec();
    shape.push(r.outputs());
    Some(wire::tensor_f64(&shape, &r.apply_rows(latents)))
}

/// The pool job of a Plan: start latent, then the planner.
fn plan_job(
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

#[tonic::async_trait]
impl pb::cknet_server::Cknet for CknetService {
    async fn get_model_info(
        &self,
        req: Request<pb::GetModelInfoRequest>,
    ) -> std::result::Result<Response<pb::ModelInfo>, Status> {
        let call = Call::start(&self.metrics, "GetModelInfo", &req);
        let info = self
            .models
            .get(&req.get_ref().model)
            .map(|served| self.model_info(&served));
        call.finish(info)
    }

    async fn list_models(
        &self,
        req: Request<pb::ListModelsRequest>,
    ) -> std::result::Result<Response<pb::ListModelsResponse>, Status> {
        let call = Call::start(&self.metrics, "ListModels", &req);
        let models = self.models.list();
        call.finish(Ok(pb::ListModelsResponse {
            models: models.iter().map(|s| self.model_info(s)).collect(),
            default_model: self.models.default_name().to_string(),
        }))
    }

    async fn encode(
        &self,
        req: Request<pb::EncodeRequest>,
    ) -> std::result::Result<Response<pb::EncodeResponse>, Status> {
        let call = Call::start(&self.metrics, "Encode", &req);
        let deadline = deadline(&req);
        let result = call
            .timed(async {
                let served = self.models.get(&req.get_ref().model)?;
                self.encode_reply(&served, req.get_ref(), deadline).await
            })
            .await;
        call.finish(result)
    }

    async fn decode(
        &self,
        req: Request<pb::DecodeRequest>,
    ) -> std::result::Result<Response<pb::DecodeResponse>, Status> {
        let call = Call::start(&self.metrics, "Decode", &req);
        let deadline = deadline(&req);
        let result = call
            .timed(async {
                let served = self.models.get(&req.get_ref().model)?;
                let cmd = convert::decode_command(req.get_ref(), &served.shape, &self.limits)?;
                let model = served.model.clone();
                self.pool
                    .run(deadline, move |token| decode_job(&model, cmd, token))
                    .await
            })
            .await;
        call.finish(result)
    }

    async fn predict(
        &self,
        req: Request<pb::PredictRequest>,
    ) -> std::result::Result<Response<pb::PredictResponse>, Status> {
        let call = Call::start(&self.metrics, "Predict", &req);
        let deadline = deadline(&req);
        let result = call
            .timed(async {
                let served = self.models.get(&req.get_ref().model)?;
                self.predict_reply(&served, req.get_ref(), deadline, CallBytes::of(&req))
                    .await
            })
            .await;
        call.finish(result)
    }

    type PredictStreamStream =
        Pin<Box<dyn Stream<Item = std::result::Result<pb::PredictChunk, Status>> + Send>>;

    async fn predict_stream(
        &self,
        req: Request<pb::PredictRequest>,
    ) -> std::result::Result<Response<Self::PredictStreamStream>, Status> {
        let call = Call::start(&self.metrics, "PredictStream", &req);
        let deadline = deadline(&req);
        let cmd = self.models.get(&req.get_ref().model).and_then(|served| {
            let cmd = convert::predict_command(req.get_ref(), &served.shape, &self.limits)?;
            if cmd.rollout.latents != pb::LatentSelection::All {
                return Err(ServeError::invalid(
                    "latent_selection",
                    "PredictStream sends every step's latents; LAST and NONE are for the unary Predict",
                ));
            }
            self.hold_stream_bytes(&cmd.rollout, &served.shape, CallBytes::of(&req))?;
            Ok((served, cmd))
        });
        let (served, cmd) = match cmd {
            Ok(cmd) => cmd,
            Err(e) => {
                return Err(call
                    .finish::<pb::PredictChunk>(Err(e))
                    .expect_err("an error stays an error"))
            }
        };
        let (tx, rx) = tokio::sync::mpsc::channel::<std::result::Result<pb::PredictChunk, Status>>(
            convert::STREAM_BUFFER,
        );
        let (model, pool, decode) = (served.model.clone(), self.pool.clone(), self.decode.clone());
        let mut response =
            Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
                as Self::PredictStreamStream);
        call.echo_id(response.metadata_mut());
        tokio::spawn(async move {
            let result = stream_chunks(model, pool, decode, cmd, deadline, &tx).await;
            call.finish_stream(&result);
            if let Err(e) = result {
                // Never wait on a client that does not read: the error is dropped if the buffer is full.
                let _ = tx.try_send(Err(e.into()));
            }
        });
        Ok(response)
    }

    async fn plan(
        &self,
        req: Request<pb::PlanRequest>,
    ) -> std::result::Result<Response<pb::PlanResponse>, Status> {
        let call = Call::start(&self.metrics, "Plan", &req);
        let deadline = deadline(&req);
        let result = call
            .timed(async {
                let served = self.models.get(&req.get_ref().model)?;
                if served.model.readout.is_none() {
                    return Err(crate::control::Error::NoReadout.into());
                }
                let cmd = convert::plan_command(
                    req.get_ref(),
                    &served.shape,
                    &served.model,
                    &self.limits,
                )?;
                let lane = cmd.start.lane();
                let (model, regulators) = (served.model.clone(), served.regulators.clone());
                let decode = self.decode.clone();
                self.pool
                    .run_in(lane, deadline, move |token| {
                        plan_job(&model, &regulators, &decode, cmd, token)
                    })
                    .await
            })
            .await;
        call.finish(result)
    }

    type ControlStream =
        Pin<Box<dyn Stream<Item = std::result::Result<pb::Action, Status>> + Send>>;

    async fn control(
        &self,
        req: Request<tonic::Streaming<pb::Observation>>,
    ) -> std::result::Result<Response<Self::ControlStream>, Status> {
        let (tx, rx) = tokio::sync::mpsc::channel::<std::result::Result<pb::Action, Status>>(4);
        let session = ControlSession {
            models: self.models.clone(),
            pool: self.pool.clone(),
            decode: self.decode.clone(),
            limits: self.limits,
            metrics: self.metrics.clone(),
        };
        let call = Call::start(&self.metrics, "Control", &req);
        let inbound = req.into_inner();
        let mut response = Response::new(
            Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx)) as Self::ControlStream
        );
        call.echo_id(response.metadata_mut());
        tokio::spawn(async move {
            let result = session.run(inbound, &tx).await;
            call.finish_stream(&result);
            if let Err(e) = result {
                // Never wait on a client that does not read.
                let _ = tx.try_send(Err(e.into()));
            }
        });
        Ok(response)
    }

    async fn get_eigenvalues(
        &self,
        req: Request<pb::GetEigenvaluesRequest>,
    ) -> std::result::Result<Response<pb::GetEigenvaluesResponse>, Status> {
        let call = Call::start(&self.metrics, "GetEigenvalues", &req);
        let served = match self.models.get(&req.get_ref().model) {
            Ok(served) => served,
            Err(e) => return call.finish(Err(e)),
        };
        let model = &served.model;
        let with_vectors = req.get_ref().eigenvectors;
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
        call.finish(Ok(pb::GetEigenvaluesResponse {
            eigenvalues,
            dt: model.config.model.dt,
        }))
    }

    async fn get_controllability(
        &self,
        req: Request<pb::GetControllabilityRequest>,
    ) -> std::result::Result<Response<pb::GetControllabilityResponse>, Status> {
        let call = Call::start(&self.metrics, "GetControllability", &req);
        let served = match self.models.get(&req.get_ref().model) {
            Ok(served) => served,
            Err(e) => return call.finish(Err(e)),
        };
        let c = &served.model.facts.controllability;
        let reply = pb::GetControllabilityResponse {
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
        };
        call.finish(Ok(reply))
    }

    async fn get_system_matrices(
        &self,
        req: Request<pb::GetSystemMatricesRequest>,
    ) -> std::result::Result<Response<pb::GetSystemMatricesResponse>, Status> {
        let call = Call::start(&self.metrics, "GetSystemMatrices", &req);
        let served = match self.models.get(&req.get_ref().model) {
            Ok(served) => served,
            Err(e) => return call.finish(Err(e)),
        };
        let model = &served.model;
        let (l, n) = (model.latent(), model.controls());
        let reply = pb::GetSystemMatricesResponse {
            a: Some(wire::tensor(&[l, l], model.system.a())),
            b: Some(wire::tensor(&[l, n], model.system.b())),
            dt: model.config.model.dt,
        };
        call.finish(Ok(reply))
    }
}

/// Decodes the latents of `steps` for every candidate of a rollout `[K, h + 1, L]`:
/// `[K, len(steps), c', H, W]` in the rollout's format, or `None` when no step is asked for.
fn decode_steps(
    model: &Inference,
    rollout: &Rollout,
    latents: &[f32],
    steps: &[usize],
    token: &CancelToken,
) -> Result<Option<pb::DecodedFrames>> {
    if steps.is_empty() {
        return Ok(None);
    }
    let (l, m) = (model.latent(), &model.config.model);
    let mut selected = Vec::with_capacity(rollout.candidates * steps.len() * l);
    for k in 0..rollout.candidates {
        for &s in steps {
            let at = (k * (rollout.horizon + 1) + s) * l;
            selected.extend_from_slice(&latents[at..at + l]);
        }
    }
    let values = model
        .decode(&selected, &|| token.stopped())
        .map_err(|e| token.explain(e))?;
    let shape = [
        rollout.candidates,
        steps.len(),
        m.out_channels,
        m.height,
        m.width,
    ];
    Ok(Some(convert::decoded_frames(
        rollout.format,
        &shape,
        values,
    )))
}

/// Sends a prediction in chunks of `chunk_steps` steps. The rollout is one pool job and each chunk's
/// frames another, while the sending happens here, on the runtime: a compute thread never waits for
/// the client to read. A client that reads nothing for [`STREAM_SEND_TIMEOUT`] loses the stream.
async fn stream_chunks(
    model: Arc<Inference>,
    pool: Arc<Pool>,
    decode: Arc<DecodeLimits>,
    cmd: PredictCommand,
    deadline: Option<Instant>,
    tx: &tokio::sync::mpsc::Sender<std::result::Result<pb::PredictChunk, Status>>,
) -> Result<u64> {
    let PredictCommand { start, rollout } = cmd;
    let rollout = Arc::new(rollout);
    let (m, r) = (model.clone(), rollout.clone());
    let lane = start.lane();
    let latents = Arc::new(
        pool.run_in(lane, deadline, move |token| {
            let z0 = start_latent(&m, &decode, start, token)?;
            trajectories(&m, &r, &z0)
        })
        .await?,
    );
    let (k, h, l) = (rollout.candidates, rollout.horizon, model.latent());
    let (mut first, mut sent) = (0, 0);
    while first <= h {
        let last = (first + rollout.chunk_steps).min(h + 1);
        let len = last - first;
        let mut chunk = Vec::with_capacity(k * len * l);
        for c in 0..k {
            let at = (c * (h + 1) + first) * l;
            chunk.extend_from_slice(&latents[at..at + len * l]);
        }
        let steps: Vec<usize> = rollout
            .frame_steps
            .iter()
            .copied()
            .filter(|s| (first..last).contains(s))
            .collect();
        let frames = if steps.is_empty() {
            None
        } else {
            let (m, r, z, s) = (
                model.clone(),
                rollout.clone(),
                latents.clone(),
                steps.clone(),
            );
            pool.run(deadline, move |token| decode_steps(&m, &r, &z, &s, token))
                .await?
        };
        let message = pb::PredictChunk {
            first_step: first as u32,
            latents: Some(wire::tensor_as(rollout.latent_dtype, &[k, len, l], chunk)),
            frame_steps: steps.iter().map(|&s| s as u32).collect(),
            frames,
        };
        match tokio::time::timeout(STREAM_SEND_TIMEOUT, tx.send(Ok(message))).await {
            Ok(Ok(())) => {}
            Ok(Err(_)) => return Err(ServeError::Cancelled),
            Err(_) => {
                return Err(ServeError::DeadlineExceeded(format!(
                    "{} s waiting for the client to read the stream",
                    STREAM_SEND_TIMEOUT.as_secs()
                )))
            }
        }
        first = last;
        sent += 1;
    }
    Ok(sent)
}

/// What a Control session needs from the service; its model is the one its setup names, for the
/// whole session.
struct ControlSession {
    models: Arc<Repository>,
    pool: Arc<Pool>,
    decode: Arc<DecodeLimits>,
    limits: Limits,
    metrics: Arc<Metrics>,
}

/// The state a Control session carries from frame to frame, shared with the one pool job at a time
/// that works on it, so that a job the pool sheds loses nothing.
struct SessionState {
    planner: Planner,
    planes: PlaneStack,
    /// Frames answered so far.
    step: u64,
    /// Frames received and not yet in the stack (a shed job leaves its frame here); only the newest
    /// `c` can matter.
    backlog: std::collections::VecDeque<convert::States>,
    /// The last plan's controls `[h, n]` and how many of its steps were answered since: what a shed
    /// frame is answered with.
    last_plan: Option<(Vec<f32>, usize)>,
}

impl SessionState {
    fn new(planner: Planner, depth: usize) -> Self {
        Self {
            planner,
            planes: PlaneStack::new(depth),
            step: 0,
            backlog: Default::default(),
            last_plan: None,
        }
    }

    fn receive(&mut self, frame: convert::States) {
        if self.backlog.len() == self.planes.depth() {
            self.backlog.pop_front();
        }
        self.backlog.push_back(frame);
    }

    /// The answer to a frame the pool had no room for: the previous plan's next control, or `None`
    /// before any plan.
    fn stale_action(&mut self, n: usize) -> Option<pb::Action> {
        let (controls, used) = self.last_plan.as_mut()?;
        let steps = controls.len() / n;
        let i = (*used).min(steps - 1);
        *used += 1;
        let action = pb::Action {
            step: self.step,
            control: Some(wire::tensor(&[n], &controls[i * n..(i + 1) * n])),
            readouts: None,
            cost: f64::NAN,
            stale: true,
        };
        self.step += 1;
        Some(action)
    }
}

impl ControlSession {
    /// The next message, `None` when the client closed its side; a quiet client is an error.
    async fn next(
        &self,
        inbound: &mut tonic::Streaming<pb::Observation>,
    ) -> Result<Option<pb::Observation>> {
        match tokio::time::timeout(self.limits.control_idle, inbound.message()).await {
            Err(_) => Err(ServeError::DeadlineExceeded(format!(
                "{:.1} s without a message; the Control session is closed",
                self.limits.control_idle.as_secs_f64()
            ))),
            Ok(Err(status)) => Err(ServeError::invalid("observation", status.message())),
            Ok(Ok(message)) => Ok(message),
        }
    }

    /// Runs the session until the client closes it; returns the frames answered.
    async fn run(
        &self,
        mut inbound: tonic::Streaming<pb::Observation>,
        tx: &tokio::sync::mpsc::Sender<std::result::Result<pb::Action, Status>>,
    ) -> Result<u64> {
        let Some(first) = self.next(&mut inbound).await? else {
            return Ok(0);
        };
        let setup = first
            .setup
            .as_ref()
            .ok_or_else(|| ServeError::invalid("setup", "the first message sets the task"))?;
        let served = self.models.get(&setup.model)?;
        if served.model.readout.is_none() {
            return Err(crate::control::Error::NoReadout.into());
        }
        let (task, method, warm) = convert::plan_task(setup, &served.model, &self.limits)?;
        let (model, regulators) = (served.model.clone(), served.regulators.clone());
        let depth = served.shape.input.stack;
        // Solving the LQR problem takes up to ~100 ms: on the pool, like every computation.
        let state = self
            .pool
            .run(None, move |_| {
                let mut planner = Planner::with_cache(model, task, method, Some(&regulators))?;
                if let Some(w) = warm {
                    planner.warm_start(&w)?;
                }
                Ok(SessionState::new(planner, depth))
            })
            .await?;
        let state = Arc::new(std::sync::Mutex::new(state));
        let mut pending = first.frame.is_some().then_some(first);
        loop {
            let obs = match pending.take() {
                Some(obs) => obs,
                None => match self.next(&mut inbound).await? {
                    Some(obs) => obs,
                    None => return Ok(lock_session(&state)?.step),
                },
            };
            let frame = convert::control_frame(&obs, &served.shape)?;
            let lane = frame.lane();
            lock_session(&state)?.receive(frame);
            let (model, decode, shared) =
                (served.model.clone(), self.decode.clone(), state.clone());
            let action = match self
                .pool
                .run_in(lane, None, move |token| {
                    control_step(&model, &decode, &mut *lock_session(&shared)?, token)
                })
                .await
            {
                Ok(action) => action,
                Err(busy @ ServeError::ResourceExhausted { .. }) => {
                    let action = lock_session(&state)?
                        .stale_action(served.model.controls())
                        .ok_or(busy)?;
                    self.metrics.shed_frame("Control");
                    action
                }
                Err(e) => return Err(e),
            };
            match tokio::time::timeout(STREAM_SEND_TIMEOUT, tx.send(Ok(action))).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) => return Err(ServeError::Cancelled),
                Err(_) => {
                    return Err(ServeError::DeadlineExceeded(format!(
                        "{} s waiting for the client to read its actions",
                        STREAM_SEND_TIMEOUT.as_secs()
                    )))
                }
            }
        }
    }
}

/// The session's state; no job holds the lock when the runtime takes it (at most one runs per
/// session, and it is awaited).
fn lock_session(
    state: &std::sync::Mutex<SessionState>,
) -> Result<std::sync::MutexGuard<'_, SessionState>> {
    state
        .lock()
        .map_err(|_| ServeError::Internal("a Control step panicked".into()))
}

/// One frame of a Control session: preprocess the frames received since the last step into the
/// stack, encode, plan.
fn control_step(
    model: &Inference,
    decode: &DecodeLimits,
    session: &mut SessionState,
    token: &CancelToken,
) -> Result<pb::Action> {
    let mut state = None;
    // A frame leaves the backlog once it is in the stack: one whose decode is refused for lack of
    // budget (answered stale) is tried again with the next frame.
    while let Some(frame) = session.backlog.front() {
        let plane = frame.clone().resolve(decode, &|| token.stopped())?;
        session.backlog.pop_front();
        state = Some(session.planes.push(plane));
    }
    let state =
        state.ok_or_else(|| ServeError::Internal("a Control step without a frame".into()))?;
    let z = model.encode(&state).map_err(|e| token.explain(e))?.mean;
    let plan = session.planner.plan(&z)?;
    let n = model.controls();
    let (_, readouts) = plan_tensors(model, &session.planner, &plan);
    let action = pb::Action {
        step: session.step,
        control: Some(wire::tensor(&[n], &plan.controls[..n])),
        readouts: Some(readouts),
        cost: plan.cost,
        stale: false,
    };
    session.last_plan = Some((plan.controls, 1));
    session.step += 1;
    Ok(action)
}
