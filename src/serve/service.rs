//! The `cknet.v1.Cknet` service. Each handler is an adapter: `command` parses the request into a typed
//! command (every bad field is `INVALID_ARGUMENT` naming it), a job on the compute pool runs it through
//! the inference core into a domain result (`rpc/`, a file per RPC), the result goes on the wire once,
//! and [`Call::finish`] logs the call and maps its error.

use super::budget::CallBytes;
use super::call::Call;
use super::command;
use super::engine::Pool;
use super::error::ServeError;
use super::images::DecodeLimits;
use super::limits::Limits;
use super::metrics::Metrics;
use super::reply;
use super::repository::Repository;
use super::rpc::{self, control::ControlSession};
use crate::wire::pb;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

pub struct CknetService {
    pub models: Arc<Repository>,
    pub pool: Arc<Pool>,
    pub limits: Limits,
    /// Per-request and process-wide limits on decoding images.
    pub decode: Arc<DecodeLimits>,
    pub metrics: Arc<Metrics>,
    /// One permit per Control stream that may be open ([`Limits::max_control_streams`]).
    pub control_streams: Arc<tokio::sync::Semaphore>,
    /// True once the daemon drains: open Control streams end, telling their clients to reconnect.
    pub draining: tokio::sync::watch::Receiver<bool>,
}

impl CknetService {
    pub fn new(
        models: Arc<Repository>,
        pool: Arc<Pool>,
        limits: Limits,
        metrics: Arc<Metrics>,
        draining: tokio::sync::watch::Receiver<bool>,
    ) -> Self {
        Self {
            metrics,
            models,
            pool,
            limits,
            control_streams: Arc::new(tokio::sync::Semaphore::new(limits.max_control_streams)),
            draining,
            decode: Arc::new(DecodeLimits::new(
                limits.decode_budget_bytes,
                limits.max_request_pixels,
            )),
        }
    }
}

/// The retry delay a Control stream refused for the cap is told: streams last minutes, so a slot
/// opens on that scale rather than a job's milliseconds.
const CONTROL_STREAM_RETRY: Duration = Duration::from_secs(1);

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
                let cmd = Arc::new(command::decode_command(
                    req.get_ref(),
                    &served.shape,
                    &self.limits,
                )?);
                let (model, job) = (served.model.clone(), cmd.clone());
                let frames = self
                    .pool
                    .run(deadline, move |token| {
                        rpc::decode::decode_job(&model, &job, token)
                    })
                    .await?;
                Ok(rpc::decode::into_wire(&served.model, &cmd, frames))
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
            let cmd = command::predict_command(req.get_ref(), &served.shape, &self.limits)?;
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
            reply::STREAM_BUFFER,
        );
        let (model, pool, decode) = (served.model.clone(), self.pool.clone(), self.decode.clone());
        let shape = served.shape.clone();
        let mut response =
            Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
                as Self::PredictStreamStream);
        call.echo_id(response.metadata_mut());
        tokio::spawn(async move {
            let result =
                rpc::predict_stream::stream_chunks(model, pool, decode, shape, cmd, deadline, &tx)
                    .await;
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
                let cmd = command::plan_command(
                    req.get_ref(),
                    &served.shape,
                    &served.model,
                    &self.limits,
                )?;
                let lane = cmd.start.lane();
                let (model, regulators) = (served.model.clone(), served.regulators.clone());
                let decode = self.decode.clone();
                let planned = self
                    .pool
                    .run_in(lane, deadline, move |token| {
                        rpc::plan::plan_job(&model, &regulators, &decode, cmd, token)
                    })
                    .await?;
                Ok(planned.into_wire())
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
        let call = Call::start(&self.metrics, "Control", &req);
        let Ok(permit) = self.control_streams.clone().try_acquire_owned() else {
            let busy = ServeError::busy(
                format!(
                    "{} Control streams are open, the most this daemon keeps; retry, or connect to \
                     another replica",
                    self.limits.max_control_streams
                ),
                CONTROL_STREAM_RETRY,
            );
            return Err(call.refuse_stream(busy));
        };
        let (tx, rx) = tokio::sync::mpsc::channel::<std::result::Result<pb::Action, Status>>(4);
        let session = ControlSession {
            models: self.models.clone(),
            pool: self.pool.clone(),
            decode: self.decode.clone(),
            limits: self.limits,
            metrics: self.metrics.clone(),
            draining: self.draining.clone(),
        };
        let inbound = req.into_inner();
        let mut response = Response::new(
            Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx)) as Self::ControlStream
        );
        call.echo_id(response.metadata_mut());
        tokio::spawn(async move {
            let result = session.run(inbound, &tx).await;
            drop(permit);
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
        call.finish(Ok(rpc::info::eigenvalues(
            &served.model,
            req.get_ref().eigenvectors,
        )))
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
        call.finish(Ok(rpc::info::controllability(&served.model)))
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
        call.finish(Ok(rpc::info::system_matrices(&served.model)))
    }
}
