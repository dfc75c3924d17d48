//! KServe Open Inference Protocol v2 over loopback with the generated client: ModelInfer answers what
//! the native Encode and Predict answer, and bad inputs are refused naming the field. (CI also runs
//! the real `tritonclient[grpc]` against the daemon: `python/tests/test_oip.py`.)

mod common;

use cknet::serve::pb::oip::grpc_inference_service_client::GrpcInferenceServiceClient;
use cknet::serve::pb::oip::{self, model_infer_request::InferInputTensor};
use cknet::serve::{pb, ServeOptions};
use cknet::wire;
use tonic::Code;

fn f32_bytes(values: &[f32]) -> bytes::Bytes {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn input(name: &str, datatype: &str, shape: &[i64]) -> InferInputTensor {
    InferInputTensor {
        name: name.into(),
        datatype: datatype.into(),
        shape: shape.to_vec(),
        ..Default::default()
    }
}

fn floats(raw: &[u8]) -> Vec<f32> {
    raw.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[tokio::test]
async fn model_infer_encodes_and_rolls_out_like_the_native_api() {
    let server = common::start(ServeOptions::default()).await;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut oip = GrpcInferenceServiceClient::new(channel);
    let mut native = server.client().await;
    let model = server.model.clone();
    let m = &model.config.model;
    let (c, h, w, l) = (m.stack as i64, m.height as i64, m.width as i64, m.latent);
    let name = model.config.name.clone();

    assert!(
        oip.server_live(oip::ServerLiveRequest {})
            .await
            .unwrap()
            .into_inner()
            .live
    );
    assert!(
        oip.server_ready(oip::ServerReadyRequest {})
            .await
            .unwrap()
            .into_inner()
            .ready
    );
    let ready = |name: &str| oip::ModelReadyRequest {
        name: name.into(),
        version: String::new(),
    };
    assert!(
        oip.model_ready(ready(&name))
            .await
            .unwrap()
            .into_inner()
            .ready
    );
    assert!(
        !oip.model_ready(ready("nope"))
            .await
            .unwrap()
            .into_inner()
            .ready
    );
    let meta = oip
        .model_metadata(oip::ModelMetadataRequest {
            name: name.clone(),
            version: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(meta.inputs[0].name, "frames");
    assert_eq!(meta.inputs[0].shape, vec![-1, c, h, w]);

    // Two states: ModelInfer(frames) = Encode.
    let states: Vec<f32> = (0..2 * model.state_len())
        .map(|i| (i % 7) as f32 / 7.0)
        .collect();
    let reply = oip
        .model_infer(oip::ModelInferRequest {
            model_name: name.clone(),
            id: "req-1".into(),
            inputs: vec![input("frames", "FP32", &[2, c, h, w])],
            raw_input_contents: vec![f32_bytes(&states)],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.id, "req-1");
    assert_eq!(reply.outputs[0].name, "latent");
    assert_eq!(reply.outputs[0].shape, vec![2, l as i64]);
    let encoded = native
        .encode(pb::EncodeRequest {
            frames: Some(pb::Frames {
                source: Some(pb::frames::Source::Tensor(wire::tensor(
                    &[2, m.stack, m.height, m.width],
                    &states,
                ))),
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let z = floats(&reply.raw_output_contents[0]);
    assert_eq!(
        z,
        wire::dense(encoded.latent.as_ref().unwrap(), "latent")
            .unwrap()
            .values
    );

    // latent [1, L] + controls [K, h, n], the elements as typed contents this time: = Predict.
    let controls: Vec<f32> = (0..3 * 5).map(|i| (i as f32 - 7.0) / 7.0).collect();
    let mut latent = input("latent", "FP32", &[1, l as i64]);
    latent.contents = Some(oip::InferTensorContents {
        fp32_contents: z[..l].to_vec(),
        ..Default::default()
    });
    let mut ctrl = input("controls", "FP32", &[3, 5, 1]);
    ctrl.contents = Some(oip::InferTensorContents {
        fp32_contents: controls.clone(),
        ..Default::default()
    });
    let rolled = oip
        .model_infer(oip::ModelInferRequest {
            model_name: String::new(),
            inputs: vec![latent, ctrl],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(rolled.outputs[0].name, "latents");
    assert_eq!(rolled.outputs[0].shape, vec![3, 6, l as i64]);
    let predicted = native
        .predict(pb::PredictRequest {
            start: Some(pb::predict_request::Start::Latent(wire::tensor(
                &[l],
                &z[..l],
            ))),
            horizon: 5,
            controls: Some(wire::tensor(&[3, 5, 1], &controls)),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        floats(&rolled.raw_output_contents[0]),
        wire::dense(predicted.latents.as_ref().unwrap(), "latents")
            .unwrap()
            .values
    );

    // The request parameter `reencode_every` is Predict's: the same latents as the native call.
    let reencoded_request = |every: oip::infer_parameter::ParameterChoice| oip::ModelInferRequest {
        model_name: String::new(),
        parameters: [(
            "reencode_every".to_string(),
            oip::InferParameter {
                parameter_choice: Some(every),
            },
        )]
        .into(),
        inputs: vec![
            input("latent", "FP32", &[1, l as i64]),
            input("controls", "FP32", &[3, 5, 1]),
        ],
        raw_input_contents: vec![f32_bytes(&z[..l]), f32_bytes(&controls)],
        ..Default::default()
    };
    use oip::infer_parameter::ParameterChoice;
    let reencoded = oip
        .model_infer(reencoded_request(ParameterChoice::Int64Param(2)))
        .await
        .unwrap()
        .into_inner();
    let native_reencoded = native
        .predict(pb::PredictRequest {
            start: Some(pb::predict_request::Start::Latent(wire::tensor(
                &[l],
                &z[..l],
            ))),
            horizon: 5,
            controls: Some(wire::tensor(&[3, 5, 1], &controls)),
            reencode_every: 2,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(native_reencoded.reencoded_steps, vec![2, 4]);
    let native_latents = wire::dense(native_reencoded.latents.as_ref().unwrap(), "latents")
        .unwrap()
        .values;
    assert_eq!(floats(&reencoded.raw_output_contents[0]), native_latents);
    assert_ne!(floats(&rolled.raw_output_contents[0]), native_latents);
    for (every, needle) in [
        (ParameterChoice::BoolParam(true), "int64_param"),
        (ParameterChoice::Int64Param(-1), "not a step count"),
    ] {
        let err = oip.model_infer(reencoded_request(every)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
        assert!(
            err.message().starts_with("parameters.reencode_every")
                && err.message().contains(needle),
            "{}",
            err.message()
        );
    }

    // Refusals name what is wrong.
    let bad = |inputs: Vec<InferInputTensor>, raw: Vec<bytes::Bytes>| oip::ModelInferRequest {
        model_name: name.clone(),
        inputs,
        raw_input_contents: raw,
        ..Default::default()
    };
    for (request, code, needle) in [
        (
            bad(vec![input("frames", "FP16", &[1, c, h, w])], vec![]),
            Code::InvalidArgument,
            "inputs[0].datatype",
        ),
        (
            bad(vec![input("pixels", "FP32", &[1])], vec![f32_bytes(&[0.0])]),
            Code::InvalidArgument,
            "pixels",
        ),
        (
            bad(
                vec![input("frames", "FP32", &[1, c, h, w])],
                vec![f32_bytes(&[0.0; 3])],
            ),
            Code::InvalidArgument,
            "frames",
        ),
        (
            bad(vec![input("frames", "FP32", &[-1, c, h, w])], vec![]),
            Code::InvalidArgument,
            "inputs[0].shape",
        ),
        (
            bad(
                vec![
                    input("latent", "FP32", &[1, l as i64]),
                    input("controls", "FP32", &[3, 5]),
                ],
                vec![f32_bytes(&vec![0.0; l]), f32_bytes(&[0.0; 15])],
            ),
            Code::InvalidArgument,
            "controls.shape",
        ),
        (
            oip::ModelInferRequest {
                model_name: "nope".into(),
                ..Default::default()
            },
            Code::NotFound,
            "nope",
        ),
    ] {
        let err = oip.model_infer(request).await.unwrap_err();
        assert_eq!(err.code(), code, "{}", err.message());
        assert!(err.message().contains(needle), "{}", err.message());
    }
    server.shutdown().await;
}
