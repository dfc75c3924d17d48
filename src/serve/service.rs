//! The `cknet.v1.Cknet` service: validate the request, run the compute on the pool, convert the answer.

use super::convert::{self, InputGeometry};
use super::engine::{CancelToken, LoadedModel, Pool};
use super::error::{Result, ServeError};
use super::pb;
use super::Limits;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

/// Candidate-steps of a latent-only Predict answered on the async runtime (64 × 120 takes ~0.25 ms).
const INLINE_ROLLOUT_STEPS: usize = 64 * 128;

pub struct CknetService {
    pub model: Arc<LoadedModel>,
    pub pool: Arc<Pool>,
    pub limits: Limits,
}

/// A validated Predict request.
struct PredictPlan {
    z0: Vec<f32>,
    controls: Vec<f32>,
    candidates: usize,
    horizon: usize,
    frame_steps: Vec<usize>,
    format: pb::FrameFormat,
    chunk_steps: usize,
}

/// Parses `grpc-timeout` (e.g. `200m`, `5S`) into a deadline.
fn deadline<T>(req: &Request<T>) -> Option<Instant> {
    let raw = req.metadata().get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = raw.split_at(raw.len().checked_sub(1)?);
    let value: u64 = digits.parse().ok()?;
    let d = match unit {
        "H" => Duration::from_secs(value * 3600),
        "M" => Duration::from_secs(value * 60),
        "S" => Duration::from_secs(value),
        "m" => Duration::from_millis(value),
        "u" => Duration::from_micros(value),
        "n" => Duration::from_nanos(value),
        _ => return None,
    };
    Some(Instant::now() + d)
}

/// Logs one line per request: method, status, latency and the reply's encoded size (never payloads).
fn finish<T: prost::Message>(
    method: &'static str,
    started: Instant,
    result: Result<T>,
) -> std::result::Result<Response<T>, Status> {
    let micros = started.elapsed().as_micros() as u64;
    match result {
        Ok(v) => {
            tracing::debug!(
                method,
                micros,
                status = "OK",
                reply_bytes = v.encoded_len(),
                "request"
            );
            Ok(Response::new(v))
        }
        Err(e) => {
            let status: Status = e.into();
            tracing::info!(method, micros, status = ?status.code(), message = status.message(), "request failed");
            Err(status)
        }
    }
}

impl CknetService {
    fn geometry(&self) -> InputGeometry {
        let m = &self.model.config.model;
        InputGeometry {
            stack: m.stack,
            height: m.height,
            width: m.width,
        }
    }

    fn states(&self, frames: &pb::Frames, field: &str) -> Result<(usize, Vec<f32>)> {
        convert::states(
            frames,
            field,
            self.geometry(),
            self.model.config.model.preprocess.as_ref(),
            self.limits.max_batch,
        )
    }

    fn latents(&self, t: Option<&pb::Tensor>, field: &str) -> Result<(usize, Vec<f32>)> {
        let t = t.ok_or_else(|| ServeError::invalid(field, "required"))?;
        let d = convert::dense(t, field)?;
        let l = self.model.latent();
        let n = match d.shape[..] {
            [x] if x == l => 1,
            [n, x] if x == l => n,
            _ => {
                return Err(ServeError::invalid(
                    format!("{field}.shape"),
                    format!("{:?}, the latent is [{l}] or [N, {l}]", d.shape),
                ))
            }
        };
        if n > self.limits.max_batch {
            return Err(ServeError::invalid(
                format!("{field}.shape"),
                format!("batch {n} is above the limit {}", self.limits.max_batch),
            ));
        }
        Ok((n, d.values))
    }

    /// Everything about a Predict request that can be checked before compute. Frames still need
    /// encoding: returned as `Err(states)` in the first slot.
    #[allow(clippy::type_complexity)]
    fn plan(
        &self,
        req: &pb::PredictRequest,
    ) -> Result<(std::result::Result<Vec<f32>, Vec<f32>>, PredictPlan)> {
        let l = self.model.latent();
        let n = self.model.controls();
        let horizon = req.horizon as usize;
        if horizon == 0 || horizon > self.limits.max_horizon {
            return Err(ServeError::invalid(
                "horizon",
                format!("{horizon} must be within 1..={}", self.limits.max_horizon),
            ));
        }
        let start = match &req.start {
            None => return Err(ServeError::invalid("start", "set `frames` or `latent`")),
            Some(pb::predict_request::Start::Latent(t)) => {
                let (count, z) = self.latents(Some(t), "latent")?;
                if count != 1 {
                    return Err(ServeError::invalid(
                        "latent.shape",
                        "predict starts from one latent",
                    ));
                }
                Ok(z)
            }
            Some(pb::predict_request::Start::Frames(f)) => {
                let (count, states) = self.states(f, "frames")?;
                if count != 1 {
                    return Err(ServeError::invalid(
                        "frames",
                        format!("predict starts from one state, got {count}"),
                    ));
                }
                Err(states)
            }
        };
        let (candidates, controls) = match (&req.controls, n) {
            (None, 0) => (1, vec![]),
            (None, _) => {
                return Err(ServeError::invalid(
                    "controls",
                    format!("required: [{horizon}, {n}] or [K, {horizon}, {n}]"),
                ))
            }
            (Some(t), _) => {
                let d = convert::dense(t, "controls")?;
                let k = match d.shape[..] {
                    [h, m] if h == horizon && m == n => 1,
                    [k, h, m] if h == horizon && m == n => k,
                    _ => {
                        return Err(ServeError::invalid(
                            "controls.shape",
                            format!("{:?}, expected [{horizon}, {n}] or [K, {horizon}, {n}] (horizon {horizon}, n = {n})", d.shape),
                        ))
                    }
                };
                if k > self.limits.max_candidates {
                    return Err(ServeError::invalid(
                        "controls.shape",
                        format!(
                            "{k} candidates, the limit is {}",
                            self.limits.max_candidates
                        ),
                    ));
                }
                (k, d.values)
            }
        };
        let selection: pb::FrameSelection =
            convert::enum_field(req.frame_selection, "frame_selection")?;
        let format: pb::FrameFormat = convert::enum_field(req.format, "format")?;
        let frame_steps: Vec<usize> = match selection {
            pb::FrameSelection::Unspecified | pb::FrameSelection::None => vec![],
            pb::FrameSelection::Last => vec![horizon],
            pb::FrameSelection::Every => {
                let stride = (req.frame_stride as usize).max(1);
                let mut steps: Vec<usize> = (stride..=horizon).step_by(stride).collect();
                if steps.last() != Some(&horizon) {
                    steps.push(horizon);
                }
                steps
            }
        };
        let frames_out = candidates * frame_steps.len();
        if frames_out > self.limits.max_batch * 16 {
            return Err(ServeError::invalid(
                "frame_selection",
                format!(
                    "{frames_out} frames requested, the limit is {}",
                    self.limits.max_batch * 16
                ),
            ));
        }
        let chunk_steps = match req.chunk_steps {
            0 => 10,
            c => c as usize,
        };
        debug_assert!(start.as_ref().map_or(true, |z| z.len() == l));
        Ok((
            start,
            PredictPlan {
                z0: vec![],
                controls,
                candidates,
                horizon,
                frame_steps,
                format,
                chunk_steps,
            },
        ))
    }
}

/// Runs a Predict plan on a compute thread: encode (if needed), roll out, decode the selected frames.
fn execute(
    model: &LoadedModel,
    plan: &PredictPlan,
    token: &CancelToken,
) -> Result<pb::PredictResponse> {
    let l = model.latent();
    let latents = model.rollout(&plan.z0, &plan.controls, plan.candidates, plan.horizon);
    let frames = decode_steps(model, plan, &latents, &plan.frame_steps, token)?;
    Ok(pb::PredictResponse {
        latents: Some(convert::tensor(
            &[plan.candidates, plan.horizon + 1, l],
            &latents,
        )),
        frame_steps: plan.frame_steps.iter().map(|&s| s as u32).collect(),
        frames,
    })
}

#[tonic::async_trait]
impl pb::cknet_server::Cknet for CknetService {
    async fn get_model_info(
        &self,
        _req: Request<pb::GetModelInfoRequest>,
    ) -> std::result::Result<Response<pb::ModelInfo>, Status> {
        let started = Instant::now();
        let c = &self.model.config;
        let m = &c.model;
        let p = &self.model.provenance;
        let info = pb::ModelInfo {
            name: c.name.clone(),
            server_version: env!("CARGO_PKG_VERSION").into(),
            env: m.env.map(|e| e.name().to_string()).unwrap_or_default(),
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
            parameters: self.model.parameters as u64,
        };
        finish("GetModelInfo", started, Ok(info))
    }

    async fn encode(
        &self,
        req: Request<pb::EncodeRequest>,
    ) -> std::result::Result<Response<pb::EncodeResponse>, Status> {
        let started = Instant::now();
        let deadline = deadline(&req);
        let result = async {
            let frames = req
                .get_ref()
                .frames
                .as_ref()
                .ok_or_else(|| ServeError::invalid("frames", "required"))?;
            let (n, states) = self.states(frames, "frames")?;
            let model = self.model.clone();
            let (mean, log_var) = self
                .pool
                .run(deadline, move |_| model.encode(n, states))
                .await?;
            let l = self.model.latent();
            Ok(pb::EncodeResponse {
                latent: Some(convert::tensor(&[n, l], &mean)),
                log_variance: log_var.map(|v| convert::tensor(&[n, l], &v)),
            })
        }
        .await;
        finish("Encode", started, result)
    }

    async fn decode(
        &self,
        req: Request<pb::DecodeRequest>,
    ) -> std::result::Result<Response<pb::DecodeResponse>, Status> {
        let started = Instant::now();
        let deadline = deadline(&req);
        let result = async {
            let r = req.get_ref();
            let format: pb::FrameFormat = convert::enum_field(r.format, "format")?;
            let (n, z) = self.latents(r.latent.as_ref(), "latent")?;
            let model = self.model.clone();
            let values = self
                .pool
                .run(deadline, move |token| model.decode(&z, token))
                .await?;
            let m = &self.model.config.model;
            Ok(pb::DecodeResponse {
                frames: Some(convert::decoded_frames(
                    format,
                    &[n, m.out_channels, m.height, m.width],
                    &values,
                )),
            })
        }
        .await;
        finish("Decode", started, result)
    }

    async fn predict(
        &self,
        req: Request<pb::PredictRequest>,
    ) -> std::result::Result<Response<pb::PredictResponse>, Status> {
        let started = Instant::now();
        let deadline = deadline(&req);
        let result = async {
            let (start, mut plan) = self.plan(req.get_ref())?;
            let model = self.model.clone();
            match start {
                // Small latent-only predictions are microseconds of work: answer on this thread and skip
                // the hop to the pool. Large ones (up to 1024 × 1000 steps) go to the pool, so that no
                // request holds an async worker for milliseconds.
                Ok(z0)
                    if plan.frame_steps.is_empty()
                        && plan.candidates * plan.horizon <= INLINE_ROLLOUT_STEPS =>
                {
                    plan.z0 = z0;
                    execute(&model, &plan, &CancelToken::new(deadline))
                }
                start => {
                    self.pool
                        .run(deadline, move |token| {
                            plan.z0 = match start {
                                Ok(z) => z,
                                Err(states) => model.encode(1, states)?.0,
                            };
                            execute(&model, &plan, token)
                        })
                        .await
                }
            }
        }
        .await;
        finish("Predict", started, result)
    }

    type PredictStreamStream =
        Pin<Box<dyn Stream<Item = std::result::Result<pb::PredictChunk, Status>> + Send>>;

    async fn predict_stream(
        &self,
        req: Request<pb::PredictRequest>,
    ) -> std::result::Result<Response<Self::PredictStreamStream>, Status> {
        let started = Instant::now();
        let deadline = deadline(&req);
        let (start, mut plan) = match self.plan(req.get_ref()) {
            Ok(v) => v,
            Err(e) => {
                return Err(finish::<pb::PredictChunk>("PredictStream", started, Err(e))
                    .expect_err("an error stays an error"))
            }
        };
        let (tx, rx) =
            tokio::sync::mpsc::channel::<std::result::Result<pb::PredictChunk, Status>>(4);
        let model = self.model.clone();
        let pool = self.pool.clone();
        tokio::spawn(async move {
            let sender = tx.clone();
            let result = pool
                .run(deadline, move |token| {
                    plan.z0 = match start {
                        Ok(z) => z,
                        Err(states) => model.encode(1, states)?.0,
                    };
                    stream_chunks(&model, &plan, token, &sender)
                })
                .await;
            if let Err(e) = result {
                let _ = tx.send(Err(e.into())).await;
            }
        });
        tracing::debug!(method = "PredictStream", "stream started");
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn get_eigenvalues(
        &self,
        req: Request<pb::GetEigenvaluesRequest>,
    ) -> std::result::Result<Response<pb::GetEigenvaluesResponse>, Status> {
        let started = Instant::now();
        let with_vectors = req.get_ref().eigenvectors;
        let eigenvalues = self
            .model
            .eigenvalues
            .iter()
            .zip(&self.model.eigenvectors)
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
        finish(
            "GetEigenvalues",
            started,
            Ok(pb::GetEigenvaluesResponse {
                eigenvalues,
                dt: self.model.config.model.dt,
            }),
        )
    }

    async fn get_controllability(
        &self,
        _req: Request<pb::GetControllabilityRequest>,
    ) -> std::result::Result<Response<pb::GetControllabilityResponse>, Status> {
        let started = Instant::now();
        let c = &self.model.controllability;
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
        finish("GetControllability", started, Ok(reply))
    }

    async fn get_system_matrices(
        &self,
        _req: Request<pb::GetSystemMatricesRequest>,
    ) -> std::result::Result<Response<pb::GetSystemMatricesResponse>, Status> {
        let started = Instant::now();
        let (l, n) = (self.model.latent(), self.model.controls());
        let reply = pb::GetSystemMatricesResponse {
            a: Some(convert::tensor(&[l, l], &self.model.a)),
            b: Some(convert::tensor(&[l, n], &self.model.b)),
            dt: self.model.config.model.dt,
        };
        finish("GetSystemMatrices", started, Ok(reply))
    }
}

/// Decodes the latents of `steps` for every candidate of a rollout `[K, h + 1, L]`:
/// `[K, len(steps), c', H, W]` in the plan's format, or `None` when no step is asked for.
fn decode_steps(
    model: &LoadedModel,
    plan: &PredictPlan,
    latents: &[f32],
    steps: &[usize],
    token: &CancelToken,
) -> Result<Option<pb::DecodedFrames>> {
    if steps.is_empty() {
        return Ok(None);
    }
    let (l, m) = (model.latent(), &model.config.model);
    let mut selected = Vec::with_capacity(plan.candidates * steps.len() * l);
    for k in 0..plan.candidates {
        for &s in steps {
            let at = (k * (plan.horizon + 1) + s) * l;
            selected.extend_from_slice(&latents[at..at + l]);
        }
    }
    let values = model.decode(&selected, token)?;
    let shape = [
        plan.candidates,
        steps.len(),
        m.out_channels,
        m.height,
        m.width,
    ];
    Ok(Some(convert::decoded_frames(plan.format, &shape, &values)))
}

/// Sends the prediction in chunks of `plan.chunk_steps` steps; stops when the client goes away.
fn stream_chunks(
    model: &LoadedModel,
    plan: &PredictPlan,
    token: &CancelToken,
    tx: &tokio::sync::mpsc::Sender<std::result::Result<pb::PredictChunk, Status>>,
) -> Result<()> {
    let l = model.latent();
    let (k, h) = (plan.candidates, plan.horizon);
    let latents = model.rollout(&plan.z0, &plan.controls, k, h);
    let mut first = 0;
    while first <= h {
        token.check()?;
        let last = (first + plan.chunk_steps).min(h + 1);
        let len = last - first;
        let mut chunk = Vec::with_capacity(k * len * l);
        for c in 0..k {
            let at = (c * (h + 1) + first) * l;
            chunk.extend_from_slice(&latents[at..at + len * l]);
        }
        let steps: Vec<usize> = plan
            .frame_steps
            .iter()
            .copied()
            .filter(|s| (first..last).contains(s))
            .collect();
        let frames = decode_steps(model, plan, &latents, &steps, token)?;
        let message = pb::PredictChunk {
            first_step: first as u32,
            latents: Some(convert::tensor(&[k, len, l], &chunk)),
            frame_steps: steps.iter().map(|&s| s as u32).collect(),
            frames,
        };
        if tx.blocking_send(Ok(message)).is_err() {
            return Err(ServeError::Cancelled);
        }
        first = last;
    }
    Ok(())
}
