//! Plan and the Control stream.

use super::*;

#[tokio::test]
async fn plan_answers_lqr_and_cem_and_names_bad_fields() {
    let server = common::start_model(common::plannable_model(), ServeOptions::default()).await;
    let mut client = server.client().await;
    let info = client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.readout.unwrap().names, vec!["position", "velocity"]);
    let request = |method: pb::PlanMethod| pb::PlanRequest {
        start: Some(pb::plan_request::Start::Latent(tensor(
            &[4],
            &[0.1, 0.0, 0.0, 0.0],
        ))),
        goal: Some(pb::Goal {
            target: vec![1.0, 0.0],
            cost: String::new(),
            linear: vec![],
        }),
        q: vec![1.0, 0.1],
        r: 0.1,
        u_min: Some(-0.5),
        u_max: Some(0.5),
        horizon: 8,
        method: method as i32,
        ..Default::default()
    };
    // The request's task, as the planner in process takes it.
    let task = || cknet::control::Task {
        goal: cknet::goal::Goal {
            target: vec![1.0, 0.0],
            q: vec![1.0, 0.1],
            linear: vec![],
            r: 0.1,
        },
        u_min: vec![-0.5],
        u_max: vec![0.5],
        horizon: 8,
        terminal_cost: true,
    };
    for method in [pb::PlanMethod::Lqr, pb::PlanMethod::Cem] {
        let reply = client.plan(request(method)).await.unwrap().into_inner();
        let controls = reply.controls.unwrap();
        assert_eq!(controls.shape, vec![8, 1]);
        assert!(values(&controls).iter().all(|u| (-0.5..=0.5).contains(u)));
        assert_eq!(reply.readouts.unwrap().shape, vec![9, 2]);
        let gain = reply.gain.unwrap();
        assert_eq!(gain.shape, vec![1, 4]);
        assert!(reply.cost.is_finite());
        // The gain is the planner's own K, row-major.
        let local =
            cknet::control::Planner::new(server.model.clone(), task(), cknet::control::Method::Lqr)
                .unwrap();
        let k = &local.regulator().unwrap().k;
        let want: Vec<f32> = (0..4).map(|j| k[(0, j)] as f32).collect();
        assert_eq!(values(&gain), want);
    }
    // CEM rolls its candidates out re-encoded when asked: the in-process planner's plan with the
    // same settings, and another plan than the linear rollouts give.
    let reencoded = |every: u32| pb::PlanRequest {
        reencode_every: every,
        ..request(pb::PlanMethod::Cem)
    };
    let reply = client.plan(reencoded(3)).await.unwrap().into_inner();
    let settings = cknet::control::CemSettings {
        reencode_every: 3,
        ..Default::default()
    };
    let mut local = cknet::control::Planner::new(
        server.model.clone(),
        task(),
        cknet::control::Method::Cem(settings),
    )
    .unwrap();
    let want = local.plan(&[0.1, 0.0, 0.0, 0.0]).unwrap();
    assert_eq!(values(reply.controls.as_ref().unwrap()), want.controls);
    assert_eq!(reply.cost, want.cost);
    let linear = client.plan(reencoded(0)).await.unwrap().into_inner();
    assert_ne!(linear.cost, reply.cost);
    // Encode and Predict carry the read-out too.
    let predict = pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(
            &[4],
            &[1.0, 2.0, 3.0, 0.0],
        ))),
        horizon: 2,
        controls: Some(tensor(&[2, 1], &[0.0, 0.0])),
        ..Default::default()
    };
    let p = client
        .predict(pb::PredictRequest {
            readouts: true,
            ..predict.clone()
        })
        .await
        .unwrap()
        .into_inner();
    let y = p.readouts.unwrap();
    assert_eq!(y.shape, vec![1, 3, 2]);
    assert_eq!(&values(&y)[..2], &[3.0, 3.0]);
    // Unasked, Predict spends nothing on them.
    let plain = client.predict(predict).await.unwrap().into_inner();
    assert!(plain.readouts.is_none());

    let bad = |mutate: fn(&mut pb::PlanRequest)| {
        let mut r = request(pb::PlanMethod::Lqr);
        mutate(&mut r);
        r
    };
    let cases: Vec<(pb::PlanRequest, &str)> = vec![
        (
            bad(|r| r.goal.as_mut().unwrap().target[0] = f64::NAN),
            "goal.target",
        ),
        (
            bad(|r| r.goal.as_mut().unwrap().target.push(1.0)),
            "goal.target",
        ),
        (bad(|r| r.q[1] = -1.0), "weights.q"),
        (bad(|r| r.r = f64::NAN), "weights.r"),
        (bad(|r| r.u_max = Some(-1.0)), "bounds"),
        (bad(|r| r.horizon = 0), "horizon"),
        (bad(|r| r.goal = None), "goal"),
        (
            bad(|r| r.goal.as_mut().unwrap().cost = "mountaincar-energy".into()),
            "goal.cost",
        ),
        (
            bad(|r| {
                let goal = r.goal.as_mut().unwrap();
                goal.target.clear();
                goal.cost = "nope".into();
            }),
            "goal.cost",
        ),
        (bad(|r| r.method = 9), "method"),
        (
            bad(|r| r.warm_start = Some(wire::tensor(&[3, 1], &[0.0; 3]))),
            "warm_start.shape",
        ),
        (bad(|r| r.init_std = Some(0.0)), "init_std"),
        (bad(|r| r.reencode_every = 2), "reencode_every"),
        // CEM's 128 candidates × 7 re-encoded steps × 2 frames × 3 rounds: more decoding than a call
        // may hold a compute thread for.
        (
            bad(|r| {
                r.method = pb::PlanMethod::Cem as i32;
                r.reencode_every = 1;
            }),
            "reencode_every",
        ),
        (bad(|r| r.init_std = Some(f64::INFINITY)), "init_std"),
    ];
    for (req, field) in cases {
        let status = client.plan(req).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{field}: {status:?}");
        assert!(
            status.message().starts_with(field),
            "{field}: {}",
            status.message()
        );
    }
    server.shutdown().await;

    // A model without a read-out cannot plan.
    let server = common::start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let status = client.plan(request(pb::PlanMethod::Lqr)).await.unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    server.shutdown().await;
}

#[tokio::test]
async fn a_control_session_answers_each_frame_and_a_quiet_one_is_closed() {
    let server = common::start_model(
        common::plannable_model(),
        ServeOptions {
            limits: Limits {
                control_idle: Duration::from_millis(300),
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .await;
    let mut client = server.client().await;
    let setup = common::control_setup(pb::PlanMethod::Cem);
    let first = pb::Observation {
        setup: Some(setup.clone()),
        frame: None,
    };
    let (tx, mut actions) = common::open_control(&mut client, first).await;
    for k in 0..3 {
        tx.send(common::control_frame(k)).await.unwrap();
        let action = actions.message().await.unwrap().unwrap();
        assert_eq!(action.step, k as u64);
        let u = values(action.control.as_ref().unwrap());
        assert_eq!(u.len(), 1);
        assert!((-1.0..=1.0).contains(&u[0]));
        assert_eq!(action.readouts.unwrap().shape, vec![6, 2]);
    }
    // Silence: the server closes the session.
    let started = std::time::Instant::now();
    let status = actions.message().await.unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(started.elapsed() < Duration::from_secs(5));
    drop(tx);

    // A bad setup is refused naming the field.
    let mut bad = setup;
    bad.goal.as_mut().unwrap().target[1] = f64::NAN;
    let stream = tokio_stream::iter(vec![pb::Observation {
        setup: Some(bad),
        frame: None,
    }]);
    let status = client
        .control(stream)
        .await
        .unwrap()
        .into_inner()
        .message()
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with("goal.target"),
        "{}",
        status.message()
    );
    server.shutdown().await;
}

/// The plannable model with a Kalman filter on its read-out (position, velocity).
fn filtered_plannable_model() -> std::sync::Arc<cknet::infer::Inference> {
    use cknet::analysis::filter::ReadoutFilter;
    use nalgebra::DMatrix;
    let mut model = std::sync::Arc::try_unwrap(common::plannable_model())
        .ok()
        .unwrap();
    let f = DMatrix::from_row_slice(2, 2, &[1.0, 0.1, 0.0, 0.95]);
    let (q, r) = (
        DMatrix::identity(2, 2) * 1e-4,
        DMatrix::identity(2, 2) * 1e-2,
    );
    let dare = cknet::control::lqr::dare(&f.transpose(), &DMatrix::identity(2, 2), &q, &r).unwrap();
    let gain = ReadoutFilter::gain_of(&dare.p, &r).unwrap();
    let rows = |m: &DMatrix<f64>| m.transpose().iter().copied().collect::<Vec<_>>();
    let readout = model.readout.as_mut().unwrap();
    readout.filter = Some(ReadoutFilter {
        f: rows(&f),
        g: vec![0.0, 0.1],
        h: vec![0.0, 0.0],
        feedthrough: vec![0.0, 0.0],
        gain: rows(&gain),
        process_noise: rows(&q),
        readout_noise: rows(&r),
        r2: vec![0.99, 0.8],
        transitions: 0,
        readouts: 0,
    });
    readout.validate(4, 1).unwrap();
    std::sync::Arc::new(model)
}

#[tokio::test]
async fn a_control_session_plans_on_the_filtered_read_out_and_model_info_says_so() {
    // The first read-out of each action: the estimate the plan starts from.
    async fn estimates(model: std::sync::Arc<cknet::infer::Inference>) -> (Vec<f64>, Vec<f64>) {
        let server = common::start_model(model, ServeOptions::default()).await;
        let mut client = server.client().await;
        let info = client
            .get_model_info(pb::GetModelInfoRequest::default())
            .await
            .unwrap()
            .into_inner();
        let first = pb::Observation {
            setup: Some(common::control_setup(pb::PlanMethod::Lqr)),
            frame: None,
        };
        let (tx, mut actions) = common::open_control(&mut client, first).await;
        let mut out = Vec::new();
        for k in 0..4 {
            tx.send(common::control_frame(k)).await.unwrap();
            let action = actions.message().await.unwrap().unwrap();
            assert!(!action.stale);
            out.push(values(action.readouts.as_ref().unwrap())[0] as f64);
        }
        drop(tx);
        server.shutdown().await;
        (out, info.readout.unwrap().filtered_r2)
    }
    let (plain, none) = estimates(common::plannable_model()).await;
    let (filtered, r2) = estimates(filtered_plannable_model()).await;
    assert!(none.is_empty());
    assert_eq!(r2, vec![0.99, 0.8]);
    // The first frame is taken as it is read; later ones are weighed against the prediction.
    assert!(
        (plain[0] - filtered[0]).abs() < 1e-6,
        "{plain:?} {filtered:?}"
    );
    assert!(
        plain[1..]
            .iter()
            .zip(&filtered[1..])
            .any(|(p, f)| (p - f).abs() > 1e-4),
        "{plain:?} {filtered:?}"
    );
}

#[tokio::test]
async fn control_streams_past_the_cap_are_refused_and_a_drain_tells_open_ones_how_to_go_on() {
    use tonic_types::StatusExt;
    let server = common::start_model(
        common::plannable_model(),
        ServeOptions {
            limits: Limits {
                max_control_streams: 1,
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .await;
    let mut client = server.client().await;
    let first = || pb::Observation {
        setup: Some(common::control_setup(pb::PlanMethod::Lqr)),
        frame: None,
    };
    let (tx, mut actions) = common::open_control(&mut client, first()).await;
    tx.send(common::control_frame(0)).await.unwrap();
    actions.message().await.unwrap().unwrap();
    // One stream is the cap: the next is refused at once, with when to retry.
    let status = client
        .control(tokio_stream::iter(vec![first()]))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(
        status.message().contains("1 Control streams"),
        "{}",
        status.message()
    );
    let retry = status.get_details_retry_info().expect("a RetryInfo");
    assert_eq!(retry.retry_delay, Some(Duration::from_secs(1)));
    let info = client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.limits.unwrap().max_control_streams, 1);

    // A drain ends the open stream with UNAVAILABLE saying how to go on, and does not wait for it.
    let started = std::time::Instant::now();
    let shutdown = tokio::spawn(server.shutdown());
    let status = actions.message().await.unwrap_err();
    assert_eq!(status.code(), Code::Unavailable, "{status:?}");
    assert!(
        status.message().contains("reconnect and send the setup"),
        "{}",
        status.message()
    );
    shutdown.await.unwrap();
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "the drain took {:?} (its timeout is 10 s)",
        started.elapsed()
    );
    drop(tx);
}
