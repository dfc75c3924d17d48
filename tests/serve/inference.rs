//! Encode, Decode, Predict, PredictStream and the system queries answer what the model computes in process.

use super::*;
use std::sync::Arc;

#[tokio::test]
async fn model_info_says_whether_the_readout_is_calibrated() {
    // The shipped CartPole read-out is calibrated for feedback; the planning test model's is not.
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cartpole.safetensors");
    let model = Arc::new(Inference::load(&path).unwrap());
    let slopes = model.readout.as_ref().unwrap().calibration.clone();
    assert_eq!(slopes.len(), 4, "x, ẋ, θ, θ̇");
    for (model, expected) in [(model, slopes), (common::plannable_model(), vec![])] {
        let server = common::start_model(model, ServeOptions::default()).await;
        let info = server
            .client()
            .await
            .get_model_info(pb::GetModelInfoRequest::default())
            .await
            .unwrap()
            .into_inner();
        let calibration = info.readout.unwrap().calibration;
        assert_eq!(calibration, expected);
        assert!(
            calibration.iter().all(|b| *b > 0.2 && *b < 1.0),
            "{calibration:?}"
        );
        server.shutdown().await;
    }
}

#[tokio::test]
async fn model_info_health_and_reflection() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let info = client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.name, "tiny");
    assert_eq!((info.latent_dim, info.control_dim), (4, 1));
    assert_eq!(info.input_shape, vec![2, 16, 16]);
    assert_eq!(info.limits.unwrap().max_horizon, 1000);
    assert!(info.parameters > 0);
    // The in-process server was handed its model as it is: built-in f32.
    assert_eq!(info.precision, "f32");
    assert_eq!(info.precision_reason, "f32, as handed to the daemon");

    let channel = Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "cknet.v1.Cknet".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
        ServerReflectionRequest,
    };
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = reflection
        .server_reflection_info(tokio_stream::iter(vec![request]))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("unexpected reply")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"cknet.v1.Cknet".to_string()), "{names:?}");
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );
    server.shutdown().await;
}

#[tokio::test]
async fn encode_decode_and_predict_match_the_model() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let model = server.model.clone();
    let (l, n) = (model.latent(), model.controls());
    let states = ramp(2 * 2 * 16 * 16, 1.0);
    let enc = client
        .encode(pb::EncodeRequest {
            frames: Some(pb::Frames {
                source: Some(pb::frames::Source::Tensor(tensor(&[2, 2, 16, 16], &states))),
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let z = values(enc.latent.as_ref().unwrap());
    assert_eq!(enc.latent.unwrap().shape, vec![2, l as u32]);
    assert_close(&z, &direct_encode(&model, 2, &states), 1e-5);

    let dec = client
        .decode(pb::DecodeRequest {
            latent: Some(tensor(&[2, l], &z)),
            format: pb::FrameFormat::F32 as i32,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let frames = dec.frames.unwrap().tensor.unwrap();
    assert_eq!(frames.shape, vec![2, 1, 16, 16]);
    assert_close(&values(&frames), &direct_decode(&model, &z), 1e-5);

    // Predict from frames with one control sequence and every 4th frame.
    let h = 12;
    let u = ramp(h * n, 2.0).iter().map(|v| v - 1.0).collect::<Vec<_>>();
    let reply = client
        .predict(pb::PredictRequest {
            start: Some(pb::predict_request::Start::Frames(pb::Frames {
                source: Some(pb::frames::Source::Tensor(tensor(
                    &[2, 16, 16],
                    &states[..2 * 16 * 16],
                ))),
            })),
            horizon: h as u32,
            controls: Some(tensor(&[h, n], &u)),
            frame_selection: pb::FrameSelection::Every as i32,
            frame_stride: 4,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let lat = values(reply.latents.as_ref().unwrap());
    assert_eq!(
        reply.latents.unwrap().shape,
        vec![1, h as u32 + 1, l as u32]
    );
    let want = manual_rollout(model.system.a(), model.system.b(), l, n, &z[..l], &u, h);
    assert_close(&lat, &want, 1e-4);
    assert_eq!(reply.frame_steps, vec![4, 8, 12]);
    let picked: Vec<f32> = [4, 8, 12]
        .iter()
        .flat_map(|&s| lat[s * l..(s + 1) * l].to_vec())
        .collect();
    let frames = reply.frames.unwrap().tensor.unwrap();
    assert_eq!(frames.shape, vec![1, 3, 1, 16, 16]);
    assert_close(&values(&frames), &direct_decode(&model, &picked), 1e-5);

    // PNG output decodes to 16×16 grayscale images.
    let png = client
        .decode(pb::DecodeRequest {
            latent: Some(tensor(&[l], &z[..l])),
            format: pb::FrameFormat::Png as i32,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .frames
        .unwrap()
        .png;
    assert_eq!(png.len(), 1);
    let img = image::load_from_memory(&png[0]).unwrap();
    assert_eq!((img.width(), img.height()), (16, 16));
    server.shutdown().await;
}

#[tokio::test]
async fn k_candidates_equal_k_single_calls_and_the_stream_equals_predict() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let model = server.model.clone();
    let (l, n, h, k) = (model.latent(), model.controls(), 20, 5);
    let z0 = ramp(l, 0.5);
    let controls: Vec<f32> = ramp(k * h * n, 2.0).iter().map(|v| v - 1.0).collect();
    let batch = |controls: pb::Tensor| pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(&[l], &z0))),
        horizon: h as u32,
        controls: Some(controls),
        frame_selection: pb::FrameSelection::Last as i32,
        ..Default::default()
    };
    let all = client
        .predict(batch(tensor(&[k, h, n], &controls)))
        .await
        .unwrap()
        .into_inner();
    let all_latents = values(all.latents.as_ref().unwrap());
    let all_frames = values(all.frames.as_ref().unwrap().tensor.as_ref().unwrap());
    let frame_len = 16 * 16;
    for c in 0..k {
        let one = client
            .predict(batch(tensor(
                &[h, n],
                &controls[c * h * n..(c + 1) * h * n],
            )))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            values(one.latents.as_ref().unwrap()),
            all_latents[c * (h + 1) * l..(c + 1) * (h + 1) * l]
        );
        assert_close(
            &values(one.frames.unwrap().tensor.as_ref().unwrap()),
            &all_frames[c * frame_len..(c + 1) * frame_len],
            1e-6,
        );
    }
    let mut request = batch(tensor(&[k, h, n], &controls));
    request.chunk_steps = 6;
    let mut stream = client.predict_stream(request).await.unwrap().into_inner();
    let mut per_candidate: Vec<Vec<f32>> = vec![vec![]; k];
    let mut firsts = vec![];
    while let Some(chunk) = stream.message().await.unwrap() {
        firsts.push(chunk.first_step);
        let t = chunk.latents.unwrap();
        let len = t.shape[1] as usize;
        let v = values(&t);
        for (c, acc) in per_candidate.iter_mut().enumerate() {
            acc.extend_from_slice(&v[c * len * l..(c + 1) * len * l]);
        }
    }
    assert_eq!(firsts, vec![0, 6, 12, 18]);
    assert_eq!(per_candidate.concat(), all_latents);
    server.shutdown().await;
}

#[tokio::test]
async fn f16_latents_halve_the_reply_and_round_the_f32_ones() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let model = server.model.clone();
    let (l, n, h, k) = (model.latent(), model.controls(), 30, 8);
    let request = |dtype: pb::Dtype| pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(
            &[l],
            &ramp(l, 0.5),
        ))),
        horizon: h as u32,
        controls: Some(tensor(&[k, h, n], &ramp(k * h * n, 1.0))),
        latent_dtype: dtype as i32,
        ..Default::default()
    };
    let f32_reply = client
        .predict(request(pb::Dtype::Unspecified))
        .await
        .unwrap()
        .into_inner();
    let f16_reply = client
        .predict(request(pb::Dtype::F16))
        .await
        .unwrap()
        .into_inner();
    let (wide, narrow) = (f32_reply.latents.unwrap(), f16_reply.latents.unwrap());
    assert_eq!(wide.dtype, pb::Dtype::F32 as i32);
    assert_eq!(narrow.dtype, pb::Dtype::F16 as i32);
    assert_eq!(narrow.shape, wide.shape);
    assert_eq!(narrow.data.len() * 2, wide.data.len());
    for (a, b) in values(&wide).iter().zip(values(&narrow)) {
        assert_eq!(
            b,
            half::f16::from_f32(*a).to_f32(),
            "f16 is the f32 value rounded"
        );
    }
    // The stream's chunks come in the same dtype.
    let mut stream = client
        .predict_stream(request(pb::Dtype::F16))
        .await
        .unwrap()
        .into_inner();
    while let Some(chunk) = stream.message().await.unwrap() {
        assert_eq!(chunk.latents.unwrap().dtype, pb::Dtype::F16 as i32);
    }
    let err = client.predict(request(pb::Dtype::U8)).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("latent_dtype"),
        "{}",
        err.message()
    );
    server.shutdown().await;
}

#[tokio::test]
async fn latent_selection_returns_all_the_last_or_no_latents() {
    // A model with a read-out, so that the reply's read-outs can be compared: a linear one, whose
    // LAST and NONE replies come from the condensed form, and a second-order one, whose cannot.
    check_latent_selection(common::plannable_model()).await;
    let mut model = Arc::try_unwrap(common::plannable_model()).ok().unwrap();
    let readout = model.readout.as_mut().unwrap();
    let (m, l) = (readout.outputs(), readout.latent);
    let p = cknet::analysis::readout::triangle(l);
    readout.quadratic = Some(cknet::analysis::readout::Quadratic {
        c: readout.c.clone(),
        d: readout.d.clone(),
        q: (0..m * p).map(|i| 0.1 * (i as f64 * 0.7).sin()).collect(),
        r2: vec![1.0; m],
    });
    check_latent_selection(Arc::new(model)).await;
}

async fn check_latent_selection(model: Arc<Inference>) {
    let server = common::start_model(model, ServeOptions::default()).await;
    let client = server.client().await;
    let model = server.model.clone();
    let (l, n, h, k) = (model.latent(), model.controls(), 30, 5);
    let request = |selection: pb::LatentSelection| pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(
            &[l],
            &ramp(l, 0.5),
        ))),
        horizon: h as u32,
        controls: Some(tensor(&[k, h, n], &ramp(k * h * n, 1.0))),
        latent_selection: selection as i32,
        readouts: true,
        ..Default::default()
    };
    let predict = |req: pb::PredictRequest| {
        let mut client = client.clone();
        async move { client.predict(req).await.map(|r| r.into_inner()) }
    };
    let all = predict(request(pb::LatentSelection::Unspecified))
        .await
        .unwrap();
    let all_latents = all.latents.as_ref().unwrap();
    assert_eq!(all_latents.shape, [k as u32, h as u32 + 1, l as u32]);
    assert_eq!(
        predict(request(pb::LatentSelection::All))
            .await
            .unwrap()
            .latents,
        all.latents,
        "ALL is the default"
    );
    let last = predict(request(pb::LatentSelection::Last)).await.unwrap();
    let last_latents = last.latents.as_ref().unwrap();
    assert_eq!(last_latents.shape, [k as u32, 1, l as u32]);
    let every = values(all_latents);
    let want: Vec<f32> = every
        .chunks_exact((h + 1) * l)
        .flat_map(|t| t[h * l..].to_vec())
        .collect();
    // LAST and NONE come from the condensed form (`Inference::condensed`; no trajectory
    // is rolled out): the same values as ALL's up to rounding.
    assert_close(&values(last_latents), &want, 1e-5);
    let mut without_readouts = request(pb::LatentSelection::Last);
    without_readouts.readouts = false;
    let without_readouts = predict(without_readouts).await.unwrap();
    assert_eq!(without_readouts.readouts, None);
    // (A second-order read-out's LAST reply is rolled out, this one condensed: equal up to rounding.)
    assert_close(
        &values(without_readouts.latents.as_ref().unwrap()),
        &values(last_latents),
        1e-5,
    );
    let mut nothing = request(pb::LatentSelection::None);
    nothing.readouts = false;
    let nothing = predict(nothing).await.unwrap();
    assert_eq!((nothing.latents, nothing.readouts), (None, None));
    let none = predict(request(pb::LatentSelection::None)).await.unwrap();
    assert_eq!(none.latents, None);
    // The read-outs still follow every step.
    let readouts = all.readouts.as_ref().expect("the model has a read-out");
    assert_eq!(readouts.shape, [k as u32, h as u32 + 1, 2]);
    for reply in [&none, &last] {
        let got = reply.readouts.as_ref().unwrap();
        assert_eq!(got.shape, readouts.shape);
        assert_close(&values(got), &values(readouts), 1e-5);
    }
    let err = client
        .clone()
        .predict_stream(request(pb::LatentSelection::Last))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("latent_selection"),
        "{}",
        err.message()
    );
    let mut bad = request(pb::LatentSelection::All);
    bad.latent_selection = 9;
    let err = predict(bad).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("latent_selection"),
        "{}",
        err.message()
    );
    server.shutdown().await;
}

#[tokio::test]
async fn raw_rgb_frames_encode_as_their_png_images_do() {
    let server = common::start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let frames: Vec<image::RgbImage> = (0..2)
        .map(|k| {
            image::RgbImage::from_fn(60, 40, |x, y| {
                let dark = (x as i32 - 20 - 5 * k).abs() < 4 && (y as i32 - 25).abs() < 3;
                image::Rgb(if dark { [10, 10, 10] } else { [250, 250, 250] })
            })
        })
        .collect();
    let frames_request = |source| pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(source),
        }),
        ..Default::default()
    };
    let pngs = frames
        .iter()
        .map(|f| {
            bytes::Bytes::from(cknet::imageio::png_bytes(&image::DynamicImage::ImageRgb8(
                f.clone(),
            )))
        })
        .collect();
    let from_png = client
        .encode(frames_request(pb::frames::Source::Images(
            pb::EncodedImages { images: pngs },
        )))
        .await
        .unwrap()
        .into_inner();
    let raw: Vec<u8> = frames.iter().flat_map(|f| f.as_raw().clone()).collect();
    let rgb = pb::Tensor {
        shape: vec![2, 40, 60, 3],
        dtype: pb::Dtype::U8 as i32,
        data: raw.into(),
        values: vec![],
    };
    let from_rgb = client
        .encode(frames_request(pb::frames::Source::Rgb(rgb.clone())))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        values(from_rgb.latent.as_ref().unwrap()),
        values(from_png.latent.as_ref().unwrap())
    );
    // Wrong shape, dtype and length are named.
    let mut bad = rgb.clone();
    bad.shape = vec![2, 40, 60, 4];
    let mut f32_data = rgb.clone();
    f32_data.dtype = pb::Dtype::F32 as i32;
    let mut short = rgb.clone();
    short.data = short.data.slice(1..);
    let mut odd = rgb;
    odd.shape = vec![1, 40, 60, 3];
    odd.data = odd.data.slice(..40 * 60 * 3);
    for (t, field) in [
        (bad, "frames.rgb.shape"),
        (f32_data, "frames.rgb.dtype"),
        (short, "frames.rgb.data"),
        (odd, "frames.rgb.shape"),
    ] {
        let err = client
            .encode(frames_request(pb::frames::Source::Rgb(t)))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(
            err.message().starts_with(field),
            "{field}: {}",
            err.message()
        );
    }
    server.shutdown().await;
}

/// The `k`-th frame of a Control session on the tiny model: a ramp that moves with `k`.

#[tokio::test]
async fn system_matrices_eigenvalues_and_controllability_match_the_analysis() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let model = server.model.clone();
    let m = client
        .get_system_matrices(pb::GetSystemMatricesRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(values(m.a.as_ref().unwrap()), model.system.a());
    assert_eq!(values(m.b.as_ref().unwrap()), model.system.b());
    assert_eq!(m.a.unwrap().shape, vec![4, 4]);
    assert_eq!(m.dt, model.config.model.dt);

    let e = client
        .get_eigenvalues(pb::GetEigenvaluesRequest {
            eigenvectors: true,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let want = cknet::analysis::eigenvalues(&model.facts.a, model.config.model.dt).unwrap();
    assert_eq!(e.eigenvalues.len(), want.len());
    for (got, want) in e.eigenvalues.iter().zip(&want) {
        assert_eq!(
            (got.re, got.im, got.magnitude),
            (want.re, want.im, want.magnitude)
        );
        assert_eq!(got.eigenvector_re.len(), 4);
        // A v = λ v for the returned eigenvector.
        let (vr, vi) = (&got.eigenvector_re, &got.eigenvector_im);
        for r in 0..4 {
            let (mut re, mut im) = (0.0, 0.0);
            for j in 0..4 {
                re += model.facts.a[(r, j)] * vr[j];
                im += model.facts.a[(r, j)] * vi[j];
            }
            assert!((re - (got.re * vr[r] - got.im * vi[r])).abs() < 1e-6);
            assert!((im - (got.re * vi[r] + got.im * vr[r])).abs() < 1e-6);
        }
    }
    let magnitudes: Vec<f64> = e.eigenvalues.iter().map(|v| v.magnitude).collect();
    assert!(
        magnitudes.windows(2).all(|p| p[0] >= p[1]),
        "sorted by magnitude"
    );
    let plain = client
        .get_eigenvalues(pb::GetEigenvaluesRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(plain.eigenvalues[0].eigenvector_re.is_empty());

    let c = client
        .get_controllability(pb::GetControllabilityRequest::default())
        .await
        .unwrap()
        .into_inner();
    let want = cknet::analysis::controllability(
        &model.facts.a,
        &model.facts.b,
        model.config.train.rank_tolerance,
    )
    .unwrap();
    assert_eq!((c.dim, c.kalman_rank), (4, want.kalman_rank as u32));
    assert_eq!(c.controllable, want.pbh_controllable);
    assert_eq!(c.pbh.len(), 4);
    assert_eq!(c.singular_values, want.singular_values);
    server.shutdown().await;
}

/// The steps `first..=last` of candidate `c` of trajectories `[K, h + 1, L]`.
fn steps_of(z: &[f32], (c, h, l): (usize, usize, usize), first: usize, last: usize) -> Vec<f32> {
    z[(c * (h + 1) + first) * l..(c * (h + 1) + last + 1) * l].to_vec()
}

#[tokio::test]
async fn reencoding_replaces_every_kth_latent_with_the_encoding_of_its_decoded_frames() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let model = server.model.clone();
    let (l, n, h, k, every) = (model.latent(), model.controls(), 20, 3, 6);
    let (a, b) = (model.system.a(), model.system.b());
    let z0 = ramp(l, 0.5);
    let controls: Vec<f32> = ramp(k * h * n, 2.0).iter().map(|v| v - 1.0).collect();
    let request = |reencode_every: u32| pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(&[l], &z0))),
        horizon: h as u32,
        controls: Some(tensor(&[k, h, n], &controls)),
        reencode_every,
        ..Default::default()
    };
    let plain = client.predict(request(0)).await.unwrap().into_inner();
    assert!(plain.reencoded_steps.is_empty());
    let plain = values(plain.latents.as_ref().unwrap());
    let reply = client.predict(request(every)).await.unwrap().into_inner();
    assert_eq!(reply.reencoded_steps, vec![6, 12, 18]);
    let z = values(reply.latents.as_ref().unwrap());
    for c in 0..k {
        let at = (c, h, l);
        let u = |from: usize, to: usize| controls[(c * h + from) * n..(c * h + to) * n].to_vec();
        // Up to the first re-encoding the rollout is the plain one.
        assert_close(&steps_of(&z, at, 0, 5), &steps_of(&plain, at, 0, 5), 1e-5);
        // Each re-encoded step: the state of the decoded newest frames of steps t - 1 and t, encoded
        // (the tiny model stacks 2 frames and decodes the newest), t rolled from the step before.
        let mut previous = steps_of(&plain, at, 0, 5);
        for t in [6, 12, 18] {
            let rolled_from = &previous[previous.len() - l..];
            let rolled = manual_rollout(a, b, l, n, rolled_from, &u(t - 1, t), 1);
            let behind_and_t = [rolled_from, &rolled[l..]].concat();
            let state = direct_decode(&model, &behind_and_t);
            let encoded = direct_encode(&model, 1, &state);
            assert_close(&steps_of(&z, at, t, t), &encoded, 1e-4);
            // Between re-encodings the rollout is linear from the re-encoded latent (the step that
            // ends a stretch short of h is the next re-encoding).
            let end = (t + every as usize).min(h);
            let segment = manual_rollout(a, b, l, n, &encoded, &u(t, end), end - t);
            let last = if end < h { end - 1 } else { end };
            assert_close(
                &steps_of(&z, at, t, last),
                &segment[..(last - t + 1) * l],
                1e-4,
            );
            // Steps t ..= end - 1: the next re-encoding rolls on from the last of them.
            previous = segment[..(end - t) * l].to_vec();
        }
        assert_ne!(steps_of(&z, at, 6, 6), steps_of(&plain, at, 6, 6));
    }

    // The stream sends the same latents and says which of each chunk's steps were re-encoded.
    let mut streamed = request(every);
    streamed.chunk_steps = 5;
    let mut stream = client.predict_stream(streamed).await.unwrap().into_inner();
    let (mut per_candidate, mut reencoded) = (vec![vec![]; k], vec![]);
    while let Some(chunk) = stream.message().await.unwrap() {
        reencoded.extend(chunk.reencoded_steps);
        let t = chunk.latents.unwrap();
        let len = t.shape[1] as usize;
        let v = values(&t);
        for (c, acc) in per_candidate.iter_mut().enumerate() {
            acc.extend_from_slice(&v[c * len * l..(c + 1) * len * l]);
        }
    }
    assert_eq!(reencoded, vec![6, 12, 18]);
    assert_eq!(per_candidate.concat(), z);

    // Last latents only: the reply is the re-encoded rollout's, not the condensed linear form's.
    let mut last = request(every);
    last.latent_selection = pb::LatentSelection::Last as i32;
    let last = client.predict(last).await.unwrap().into_inner();
    let want: Vec<f32> = (0..k).flat_map(|c| steps_of(&z, (c, h, l), h, h)).collect();
    assert_eq!(values(last.latents.as_ref().unwrap()), want);
    server.shutdown().await;
}
