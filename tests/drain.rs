//! Shutdown is bounded: with `drain_timeout` T, `serve` returns within T + 1 s whatever the
//! connections do — idle clients, connections that never sent the HTTP/2 preface, calls still
//! computing.

mod common;

use cknet::serve::pb;
use cknet::serve::ServeOptions;
use std::time::{Duration, Instant};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drain_ends_within_its_timeout_despite_idle_silent_and_busy_connections() {
    let drain = Duration::from_secs(1);
    let server = common::start(ServeOptions {
        drain_timeout: drain,
        ..Default::default()
    })
    .await;
    // An idle client that made one call and keeps its connection.
    let mut idle = server.client().await;
    idle.get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap();
    // A TCP connection that never says anything.
    let silent = tokio::net::TcpStream::connect(server.addr).await.unwrap();
    // Calls that keep both compute threads busy for many seconds (8 large PNGs each, 4 calls).
    let png = common::big_png();
    let mut busy = Vec::new();
    for _ in 0..4 {
        let mut client = server.client().await;
        let images = vec![png.clone(); 8];
        busy.push(tokio::spawn(async move {
            client.encode(common::images_request(images)).await
        }));
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        busy.iter().any(|c| !c.is_finished()),
        "the load ended too soon"
    );
    let started = Instant::now();
    server.shutdown().await;
    let took = started.elapsed();
    assert!(
        took < drain + Duration::from_secs(1),
        "serve returned {took:?} after the shutdown signal (drain timeout {drain:?})"
    );
    for call in busy {
        let _ = call.await;
    }
    drop((idle, silent));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_cap_wait_until_one_closes() {
    let server = common::start(ServeOptions {
        max_connections: 2,
        ..Default::default()
    })
    .await;
    let (mut a, mut b) = (server.client().await, server.client().await);
    a.get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap();
    b.get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap();
    // A third connection is accepted by the kernel but not served while two are open.
    let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .timeout(Duration::from_millis(400));
    let third = endpoint.connect_lazy();
    let mut c = pb::cknet_client::CknetClient::new(third);
    let status = c
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap_err();
    assert!(
        matches!(
            status.code(),
            tonic::Code::Cancelled | tonic::Code::DeadlineExceeded | tonic::Code::Unavailable
        ),
        "{status:?}"
    );
    drop(a);
    let started = Instant::now();
    loop {
        match c.get_model_info(pb::GetModelInfoRequest::default()).await {
            Ok(_) => break,
            Err(e) if started.elapsed() < Duration::from_secs(5) => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(e) => panic!("the third client was never served after a slot freed: {e:?}"),
        }
    }
    drop((b, c));
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_that_never_speaks_is_closed_and_frees_its_place() {
    use tokio::io::AsyncReadExt;
    let server = common::start(ServeOptions {
        max_connections: 1,
        first_byte_timeout: Duration::from_millis(300),
        ..Default::default()
    })
    .await;
    let mut silent = tokio::net::TcpStream::connect(server.addr).await.unwrap();
    let started = Instant::now();
    let mut buf = [0u8; 64];
    // The server closes it (EOF or reset), well before a test timeout.
    let closed = tokio::time::timeout(Duration::from_secs(3), async {
        loop {
            match silent.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(_) => {}
            }
        }
    })
    .await;
    assert!(closed.is_ok(), "the silent connection was kept open");
    assert!(started.elapsed() >= Duration::from_millis(250));
    // Its place under the cap of one is free again.
    let mut client = server.client().await;
    tokio::time::timeout(
        Duration::from_secs(3),
        client.get_model_info(pb::GetModelInfoRequest::default()),
    )
    .await
    .expect("the freed place was not given to the next client")
    .unwrap();
    drop(client);
    server.shutdown().await;
}

/// A drain with nothing in flight ends at once, even with a peer that sent only the HTTP/2 preface
/// (it once held the exit to the full drain timeout), and every health name a balancer may watch,
/// the server as a whole ("") included, turns NOT_SERVING as the drain begins.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drain_with_no_call_in_flight_ends_at_once_and_says_not_serving_everywhere() {
    use tokio::io::AsyncWriteExt;
    use tonic_health::pb::health_check_response::ServingStatus;
    let drain = Duration::from_secs(10);
    let server = common::start(ServeOptions {
        drain_timeout: drain,
        ..Default::default()
    })
    .await;
    let mut watches = Vec::new();
    for service in ["", "cknet.v1.Cknet", "inference.GRPCInferenceService"] {
        let mut health = server.health().await;
        let mut watch = health
            .watch(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        let first = watch.message().await.unwrap().unwrap();
        assert_eq!(first.status, ServingStatus::Serving as i32, "{service:?}");
        watches.push((service, watch, health));
    }
    let mut preface_only = tokio::net::TcpStream::connect(server.addr).await.unwrap();
    preface_only
        .write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n")
        .await
        .unwrap();
    let mut idle = server.client().await;
    idle.get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;

    let started = Instant::now();
    let stopping = tokio::spawn(server.shutdown());
    for (service, watch, _) in &mut watches {
        let next = tokio::time::timeout(Duration::from_secs(5), watch.message())
            .await
            .expect("the watch saw no change");
        if let Ok(Some(update)) = next {
            assert_eq!(
                update.status,
                ServingStatus::NotServing as i32,
                "{service:?}"
            );
        } else {
            panic!("{service:?}: the watch ended before saying NOT_SERVING: {next:?}");
        }
    }
    stopping.await.unwrap();
    let took = started.elapsed();
    assert!(
        took < Duration::from_secs(2),
        "serve returned {took:?} after the signal with nothing in flight (drain timeout {drain:?})"
    );
    drop((preface_only, idle, watches));
}
