//! `gather::H2_COPY_LIMIT` mirrors a private constant of h2 (`CHAIN_THRESHOLD_WITHOUT_VECTORED_IO`):
//! on a socket that does not write vectored, h2 copies a DATA payload shorter than that into its frame
//! buffer and chains one of that size or more, flushing before the next frame. The daemon's socket wrapper is
//! sized by it, so an h2 upgrade that moves the threshold must fail here rather than silently split
//! replies into more writes.

use bytes::Bytes;
use cknet::gather::H2_COPY_LIMIT;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use tokio::io::{AsyncRead, AsyncWrite, DuplexStream, ReadBuf};

/// A stream that records the size of every write and says it does not write vectored, as the
/// daemon's `Gathering` socket does.
struct Counting {
    inner: DuplexStream,
    writes: Arc<Mutex<Vec<usize>>>,
}

impl AsyncRead for Counting {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for Counting {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let done = Pin::new(&mut self.inner).poll_write(cx, buf);
        if let Poll::Ready(Ok(n)) = done {
            self.writes.lock().unwrap().push(n);
        }
        done
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn is_write_vectored(&self) -> bool {
        false
    }
}

/// The server's writes for one response of headers, a `payload`-byte DATA frame and trailers, all
/// queued before the connection writes (as a gRPC reply is).
async fn writes_of_a_reply(payload: usize) -> Vec<usize> {
    let (client_io, server_io) = tokio::io::duplex(1 << 20);
    let writes = Arc::new(Mutex::new(Vec::new()));
    let server_io = Counting {
        inner: server_io,
        writes: writes.clone(),
    };
    let server_writes = writes.clone();
    let server = tokio::spawn(async move {
        let mut conn = h2::server::handshake(server_io).await.unwrap();
        while let Some(request) = conn.accept().await {
            let (request, mut respond) = request.unwrap();
            let size: usize = request.uri().path()[1..].parse().unwrap();
            // Only the measured reply's writes count (not the handshake's settings and acks).
            server_writes.lock().unwrap().clear();
            let mut body = respond
                .send_response(http::Response::new(()), false)
                .unwrap();
            body.send_data(Bytes::from(vec![7u8; size]), false).unwrap();
            let mut trailers = http::HeaderMap::new();
            trailers.insert("grpc-status", "0".parse().unwrap());
            body.send_trailers(trailers).unwrap();
        }
    });
    let (mut client, connection) = h2::client::handshake(client_io).await.unwrap();
    tokio::spawn(connection);
    let mut read_reply = |size: usize| {
        let request = http::Request::get(format!("http://x/{size}"))
            .body(())
            .unwrap();
        let (response, _) = client.send_request(request, true).unwrap();
        async move {
            let mut body = response.await.unwrap().into_body();
            let mut got = 0;
            while let Some(chunk) = body.data().await {
                let chunk = chunk.unwrap();
                got += chunk.len();
                body.flow_control().release_capacity(chunk.len()).unwrap();
            }
            assert!(body.trailers().await.unwrap().is_some());
            assert_eq!(got, size);
        }
    };
    // A first reply lets the handshake's frames go out; the second is the one measured.
    read_reply(1).await;
    read_reply(payload).await;
    drop(client);
    server.abort();
    let measured = writes.lock().unwrap().clone();
    measured
}

#[tokio::test(flavor = "current_thread")]
async fn h2_copies_payloads_below_the_limit_gather_assumes_and_chains_the_others() {
    let below = H2_COPY_LIMIT - 1;
    let copied = writes_of_a_reply(below).await;
    assert_eq!(
        copied.len(),
        1,
        "a {below}-byte payload should leave with its headers and trailers in one write, took \
         {copied:?}: h2's copy threshold moved; update gather::H2_COPY_LIMIT"
    );
    assert!(copied[0] > below, "{copied:?}");
    let chained = writes_of_a_reply(H2_COPY_LIMIT).await;
    assert!(
        chained.len() >= 2,
        "a {H2_COPY_LIMIT}-byte payload should be chained and flushed apart, took {chained:?}: \
         h2's copy threshold moved; update gather::H2_COPY_LIMIT"
    );
}
