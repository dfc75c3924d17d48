//! A client that never opens its HTTP/2 flow-control window must not take the compute threads with it.
//! Written with the raw `h2` crate: grpc clients always read, so only a raw client can refuse to.

mod common;

use cknet::serve::pb;
use cknet::serve::ServeOptions;
use cknet::wire;
use prost::Message;
use std::time::{Duration, Instant};

/// One gRPC message: uncompressed flag, big-endian length, the protobuf bytes.
fn grpc_frame(msg: &impl Message) -> bytes::Bytes {
    let body = msg.encode_to_vec();
    let mut out = vec![0u8];
    out.extend((body.len() as u32).to_be_bytes());
    out.extend(body);
    bytes::Bytes::from(out)
}

/// A raw HTTP/2 connection with one PredictStream that is never read.
struct Stalled {
    conn: tokio::task::JoinHandle<()>,
    response: Option<h2::client::ResponseFuture>,
    _client: h2::client::SendRequest<bytes::Bytes>,
}

impl Drop for Stalled {
    fn drop(&mut self) {
        self.conn.abort();
    }
}

/// Opens a PredictStream asking for every frame of a long rollout, with a receive window of 0 bytes,
/// and never reads.
async fn stalled_stream(addr: std::net::SocketAddr) -> Stalled {
    let (mut client, conn) = common::raw_h2(addr, true).await;
    let request = common::grpc_head(addr, "PredictStream");
    let (response, mut send) = client.send_request(request, false).unwrap();
    let horizon = 400;
    let msg = pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(wire::tensor(
            &[4],
            &[0.1; 4],
        ))),
        horizon,
        controls: Some(wire::tensor(
            &[1, horizon as usize, 1],
            &vec![0.0; horizon as usize],
        )),
        frame_selection: pb::FrameSelection::Every as i32,
        frame_stride: 1,
        chunk_steps: 8,
        ..Default::default()
    };
    send.send_data(grpc_frame(&msg), true).unwrap();
    Stalled {
        conn,
        response: Some(response),
        _client: client,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zero_window_readers_do_not_stall_the_compute_threads() {
    let server = common::start(ServeOptions::default()).await;
    // More stalled streams than there are compute threads (2).
    let mut stalled = Vec::new();
    for _ in 0..4 {
        stalled.push(stalled_stream(server.addr).await);
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut client = server.client().await;
    let mut health = server.health().await;
    let mut worst = Duration::ZERO;
    for _ in 0..20 {
        let started = Instant::now();
        let frames = wire::tensor(&[1, 2, 16, 16], &vec![0.5; 2 * 16 * 16]);
        tokio::time::timeout(
            Duration::from_secs(2),
            client.encode(pb::EncodeRequest {
                frames: Some(pb::Frames {
                    source: Some(pb::frames::Source::Tensor(frames)),
                }),
                ..Default::default()
            }),
        )
        .await
        .expect("an Encode waited behind the stalled streams")
        .unwrap();
        health
            .check(tonic_health::pb::HealthCheckRequest::default())
            .await
            .unwrap();
        worst = worst.max(started.elapsed());
    }
    assert!(
        worst < Duration::from_millis(200),
        "Encode + health took up to {worst:?} beside the stalled readers"
    );
    // The readers really were stalled: a window of 0 lets headers through but no data.
    let response = stalled[0].response.take().unwrap().await.unwrap();
    let mut body = response.into_body();
    assert!(
        tokio::time::timeout(Duration::from_millis(200), body.data())
            .await
            .is_err(),
        "data arrived through a zero window"
    );
    drop(stalled);
    server.shutdown().await;
}
