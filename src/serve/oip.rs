//! KServe's Open Inference Protocol v2 (`inference.GRPCInferenceService`) in front of the same models:
//! liveness and readiness, server and model metadata, and `ModelInfer`, which is an Encode (input
//! `frames`) or a Predict (inputs `latent` or `frames`, and `controls`) of the native API. Requests
//! are translated into native requests and run by the same code (validation, limits, compute pool),
//! so every error is the one the native call would give, with the field named as OIP spells it.

use super::call::Call;
use super::error::{Result, ServeError};
use super::repository::Served;
use super::service::CknetService;
use crate::wire::pb::{self, oip};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use tonic::{Request, Response, Status};

/// The platform ModelMetadata names.
pub const PLATFORM: &str = "cknet";

pub struct OipService {
    cknet: Arc<CknetService>,
    /// False once the daemon drains: ServerReady and ModelReady answer false.
    ready: Arc<AtomicBool>,
}

impl OipService {
    pub fn new(cknet: Arc<CknetService>, ready: Arc<AtomicBool>) -> Self {
        Self { cknet, ready }
    }
}

/// One input tensor of a ModelInfer request, its elements as packed little-endian bytes.
struct Input {
    name: String,
    dtype: pb::Dtype,
    shape: Vec<u32>,
    data: bytes::Bytes,
}

impl Input {
    fn tensor(self) -> pb::Tensor {
        pb::Tensor {
            shape: self.shape,
            dtype: self.dtype as i32,
            data: self.data,
            values: vec![],
        }
    }
}

/// The inputs of a request: names, types and shapes checked, elements from `raw_input_contents` or
/// from `contents`.
fn inputs(req: &oip::ModelInferRequest) -> Result<Vec<Input>> {
    let raw = &req.raw_input_contents;
    if !raw.is_empty() && raw.len() != req.inputs.len() {
        return Err(ServeError::invalid(
            "raw_input_contents",
            format!(
                "{} entries for {} inputs; give one per input, in order",
                raw.len(),
                req.inputs.len()
            ),
        ));
    }
    let mut seen = std::collections::HashSet::new();
    req.inputs
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let field = |f: &str| format!("inputs[{i}].{f}");
            if !seen.insert(t.name.as_str()) {
                return Err(ServeError::invalid(field("name"), "given twice"));
            }
            let dtype = match t.datatype.as_str() {
                "FP32" => pb::Dtype::F32,
                "UINT8" => pb::Dtype::U8,
                other => {
                    return Err(ServeError::invalid(
                        field("datatype"),
                        format!("`{other}` is not served; use FP32 (or UINT8 for frames)"),
                    ))
                }
            };
            let shape = t
                .shape
                .iter()
                .map(|&d| u32::try_from(d))
                .collect::<std::result::Result<Vec<u32>, _>>()
                .map_err(|_| {
                    ServeError::invalid(field("shape"), "dimensions must be within 0..2^32")
                })?;
            let data = match (raw.get(i), &t.contents) {
                (Some(bytes), _) => bytes.clone(),
                (None, Some(c)) if dtype == pb::Dtype::F32 => c
                    .fp32_contents
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                (None, Some(c)) => c
                    .uint_contents
                    .iter()
                    .map(|&v| u8::try_from(v))
                    .collect::<std::result::Result<Vec<u8>, _>>()
                    .map_err(|_| ServeError::invalid(field("contents"), "UINT8 above 255"))?
                    .into(),
                (None, None) => {
                    return Err(ServeError::invalid(
                        field("contents"),
                        "no elements (neither contents nor raw_input_contents)",
                    ))
                }
            };
            Ok(Input {
                name: t.name.clone(),
                dtype,
                shape,
                data,
            })
        })
        .collect()
}

/// What a ModelInfer request asks for, as a native request.
enum Native {
    Encode(pb::EncodeRequest),
    Predict(pb::PredictRequest),
}

/// The request parameter `reencode_every` (an `int64_param`, 0 when absent): Predict's re-encoding.
fn reencode_every(parameters: &HashMap<String, oip::InferParameter>) -> Result<u32> {
    use oip::infer_parameter::ParameterChoice;
    match parameters
        .get("reencode_every")
        .and_then(|p| p.parameter_choice.as_ref())
    {
        None => Ok(0),
        Some(ParameterChoice::Int64Param(k)) => u32::try_from(*k).map_err(|_| {
            ServeError::invalid(
                "parameters.reencode_every",
                format!("{k} is not a step count"),
            )
        }),
        Some(_) => Err(ServeError::invalid(
            "parameters.reencode_every",
            "an int64_param: re-encode every k steps (0: never)",
        )),
    }
}

/// `frames` alone: Encode; `controls` with `latent` or `frames`: Predict over `controls`' horizon,
/// re-encoded every `reencode_every` steps.
fn native(mut inputs: Vec<Input>, served: &Served, reencode_every: u32) -> Result<Native> {
    let mut take = |name: &str| {
        inputs
            .iter()
            .position(|i| i.name == name)
            .map(|at| inputs.swap_remove(at))
    };
    let (frames, latent, controls) = (take("frames"), take("latent"), take("controls"));
    if let Some(extra) = inputs.first() {
        return Err(ServeError::invalid(
            "inputs",
            format!(
                "unknown input `{}`; the inputs are frames, latent and controls",
                super::error::truncate(extra.name.clone(), 64)
            ),
        ));
    }
    let model = served.name.clone();
    let frames = frames.map(|f| pb::Frames {
        source: Some(pb::frames::Source::Tensor(f.tensor())),
    });
    let readouts = served.model.readout.is_some();
    match (frames, latent, controls) {
        (Some(frames), None, None) => Ok(Native::Encode(pb::EncodeRequest {
            frames: Some(frames),
            model,
        })),
        (frames, latent, Some(controls)) => {
            let start = match (frames, latent) {
                (Some(f), None) => pb::predict_request::Start::Frames(f),
                (None, Some(z)) => pb::predict_request::Start::Latent(drop_batch_of_one(z)),
                _ => {
                    return Err(ServeError::invalid(
                        "inputs",
                        "a rollout starts from either `frames` or `latent`, not both",
                    ))
                }
            };
            let [_, horizon, _] = controls.shape[..] else {
                return Err(ServeError::invalid(
                    "controls.shape",
                    format!("{:?}: controls are [K, h, n]", controls.shape),
                ));
            };
            Ok(Native::Predict(pb::PredictRequest {
                start: Some(start),
                horizon,
                controls: Some(controls.tensor()),
                readouts,
                reencode_every,
                model,
                ..Default::default()
            }))
        }
        (None, Some(_), None) => Err(ServeError::invalid(
            "inputs",
            "`latent` needs `controls` [K, h, n] to roll out",
        )),
        _ => Err(ServeError::invalid(
            "inputs",
            "give `frames` (encode), or `controls` with `latent` or `frames` (roll out)",
        )),
    }
}

/// A start latent `[1, L]` (what batch-minded clients send) as the `[L]` the native API takes.
fn drop_batch_of_one(input: Input) -> pb::Tensor {
    let mut t = input.tensor();
    if t.shape.len() == 2 && t.shape[0] == 1 {
        t.shape.remove(0);
    }
    t
}

/// A native reply tensor as an OIP output (FP32, raw little-endian bytes).
fn output(
    name: &str,
    t: pb::Tensor,
) -> (oip::model_infer_response::InferOutputTensor, bytes::Bytes) {
    (
        oip::model_infer_response::InferOutputTensor {
            name: name.to_string(),
            datatype: "FP32".into(),
            shape: t.shape.iter().map(|&d| i64::from(d)).collect(),
            ..Default::default()
        },
        t.data,
    )
}

fn tensor_metadata(
    name: &str,
    datatype: &str,
    shape: &[i64],
) -> oip::model_metadata_response::TensorMetadata {
    oip::model_metadata_response::TensorMetadata {
        name: name.into(),
        datatype: datatype.into(),
        shape: shape.to_vec(),
    }
}

/// The inputs and outputs of a served model, as ModelMetadata lists them.
fn metadata(served: &Served) -> oip::ModelMetadataResponse {
    let s = &served.shape;
    let (c, h, w) = (
        s.input.stack as i64,
        s.input.height as i64,
        s.input.width as i64,
    );
    let (l, n) = (s.latent as i64, s.controls as i64);
    let mut outputs = vec![
        tensor_metadata("latent", "FP32", &[-1, l]),
        tensor_metadata("latents", "FP32", &[-1, -1, l]),
    ];
    if let Some(r) = &served.model.readout {
        outputs.push(tensor_metadata(
            "readout",
            "FP32",
            &[-1, r.outputs() as i64],
        ));
    }
    oip::ModelMetadataResponse {
        name: served.name.clone(),
        versions: vec![],
        platform: PLATFORM.into(),
        inputs: vec![
            tensor_metadata("frames", "FP32", &[-1, c, h, w]),
            tensor_metadata("latent", "FP32", &[1, l]),
            tensor_metadata("controls", "FP32", &[-1, -1, n]),
        ],
        outputs,
    }
}

impl OipService {
    async fn infer(
        &self,
        req: &oip::ModelInferRequest,
        deadline: Option<std::time::Instant>,
        bytes: Option<&super::budget::CallBytes>,
        call: &Call,
    ) -> Result<oip::ModelInferResponse> {
        let served = self.cknet.models.get(&req.model_name)?;
        let native = native(inputs(req)?, &served, reencode_every(&req.parameters)?)?;
        let mut outputs = match native {
            Native::Encode(r) => {
                let reply = call
                    .timed(self.cknet.encode_reply(&served, &r, deadline))
                    .await?;
                let mut out = vec![];
                out.extend(reply.latent.map(|t| output("latent", t)));
                out.extend(reply.readout.map(|t| output("readout", t)));
                out
            }
            Native::Predict(r) => {
                let reply = call
                    .timed(self.cknet.predict_reply(&served, &r, deadline, bytes))
                    .await?;
                let mut out = vec![];
                out.extend(reply.latents.map(|t| output("latents", t)));
                out.extend(reply.readouts.map(|t| output("readout", t)));
                out
            }
        };
        if !req.outputs.is_empty() {
            for (i, o) in req.outputs.iter().enumerate() {
                if !outputs.iter().any(|(t, _)| t.name == o.name) {
                    return Err(ServeError::invalid(
                        format!("outputs[{i}].name"),
                        format!(
                            "`{}` is not an output of this request; it has {}",
                            super::error::truncate(o.name.clone(), 64),
                            outputs
                                .iter()
                                .map(|(t, _)| t.name.as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    ));
                }
            }
            outputs.retain(|(t, _)| req.outputs.iter().any(|o| o.name == t.name));
        }
        let (outputs, raw): (Vec<_>, Vec<_>) = outputs.into_iter().unzip();
        Ok(oip::ModelInferResponse {
            model_name: served.name.clone(),
            model_version: String::new(),
            id: super::error::truncate(req.id.clone(), 128),
            parameters: Default::default(),
            outputs,
            raw_output_contents: raw,
        })
    }
}

#[tonic::async_trait]
impl oip::grpc_inference_service_server::GrpcInferenceService for OipService {
    async fn server_live(
        &self,
        _: Request<oip::ServerLiveRequest>,
    ) -> std::result::Result<Response<oip::ServerLiveResponse>, Status> {
        Ok(Response::new(oip::ServerLiveResponse { live: true }))
    }

    async fn server_ready(
        &self,
        _: Request<oip::ServerReadyRequest>,
    ) -> std::result::Result<Response<oip::ServerReadyResponse>, Status> {
        Ok(Response::new(oip::ServerReadyResponse {
            ready: self.ready.load(Ordering::Relaxed),
        }))
    }

    async fn model_ready(
        &self,
        req: Request<oip::ModelReadyRequest>,
    ) -> std::result::Result<Response<oip::ModelReadyResponse>, Status> {
        let known = self.cknet.models.get(&req.get_ref().name).is_ok();
        Ok(Response::new(oip::ModelReadyResponse {
            ready: known && self.ready.load(Ordering::Relaxed),
        }))
    }

    async fn server_metadata(
        &self,
        _: Request<oip::ServerMetadataRequest>,
    ) -> std::result::Result<Response<oip::ServerMetadataResponse>, Status> {
        Ok(Response::new(oip::ServerMetadataResponse {
            name: "cknet".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            extensions: vec![],
        }))
    }

    async fn model_metadata(
        &self,
        req: Request<oip::ModelMetadataRequest>,
    ) -> std::result::Result<Response<oip::ModelMetadataResponse>, Status> {
        let call = Call::start(&self.cknet.metrics, "ModelMetadata", &req);
        let reply = self
            .cknet
            .models
            .get(&req.get_ref().name)
            .map(|s| metadata(&s));
        call.finish(reply)
    }

    async fn model_infer(
        &self,
        req: Request<oip::ModelInferRequest>,
    ) -> std::result::Result<Response<oip::ModelInferResponse>, Status> {
        let call = Call::start(&self.cknet.metrics, "ModelInfer", &req);
        let deadline = super::service::deadline(&req);
        let bytes = super::budget::CallBytes::of(&req);
        let reply = self.infer(req.get_ref(), deadline, bytes, &call).await;
        call.finish(reply)
    }
}
