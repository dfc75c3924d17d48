//! The accept loop: at most `max_connections` open at once (a connection holds a permit until it
//! closes; beyond the cap new ones wait in the kernel's backlog), a connection that sends nothing
//! within [`FIRST_BYTE_TIMEOUT`] of being accepted is closed (keepalive pings only start after the
//! HTTP/2 handshake, so a silent socket would otherwise hold its place forever), and a failing
//! `accept` (out of file descriptors, say) backs off instead of spinning. Each connection sends what
//! h2 writes between two flushes in one `write` ([`crate::gather`]).

use crate::gather::Gathering;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::transport::server::{Connected, TcpConnectInfo};

/// How long an accepted connection may stay silent before its first byte.
pub const FIRST_BYTE_TIMEOUT: Duration = Duration::from_secs(10);

/// First and longest pause after a failed accept.
const BACKOFF_MIN: Duration = Duration::from_millis(5);
const BACKOFF_MAX: Duration = Duration::from_secs(1);

/// An accepted connection and its place under the cap.
pub struct Counted {
    stream: Gathering<TcpStream>,
    _permit: OwnedSemaphorePermit,
    /// Until the first byte arrives: when the connection is given up.
    first_byte: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Counted {
    fn new(stream: TcpStream, permit: OwnedSemaphorePermit, first_byte_timeout: Duration) -> Self {
        Self {
            // Only flushes after a chained payload wait for the frames behind it: a small reply
            // reaches its flush whole.
            stream: Gathering::new(stream, crate::gather::H2_COPY_LIMIT),
            _permit: permit,
            first_byte: Some(Box::pin(tokio::time::sleep(first_byte_timeout))),
        }
    }
}

impl Connected for Counted {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.get_ref().connect_info()
    }
}

impl AsyncRead for Counted {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let polled = Pin::new(&mut self.stream).poll_read(cx, buf);
        if self.first_byte.is_some() {
            if polled.is_ready() && buf.filled().len() > before {
                self.first_byte = None;
            } else if polled.is_pending()
                && self
                    .first_byte
                    .as_mut()
                    .is_some_and(|timer| timer.as_mut().poll(cx).is_ready())
            {
                return Poll::Ready(Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    "no byte within the first-byte timeout",
                )));
            }
        }
        polled
    }
}

impl AsyncWrite for Counted {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }
}

/// The connections `listener` accepts, as a stream for `serve_with_incoming`. The accept task ends
/// when the stream is dropped.
pub fn incoming(
    listener: TcpListener,
    max_connections: usize,
    first_byte_timeout: Duration,
) -> tokio_stream::wrappers::ReceiverStream<std::io::Result<Counted>> {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let cap = Arc::new(Semaphore::new(max_connections.max(1)));
    tokio::spawn(async move {
        let mut backoff = BACKOFF_MIN;
        loop {
            let permit = tokio::select! {
                _ = tx.closed() => return,
                permit = cap.clone().acquire_owned() => permit.expect("the semaphore is never closed"),
            };
            let accepted = tokio::select! {
                _ = tx.closed() => return,
                accepted = listener.accept() => accepted,
            };
            match accepted {
                Ok((stream, _)) => {
                    backoff = BACKOFF_MIN;
                    // Small Predict replies need it; serve_with_incoming does not set it.
                    let _ = stream.set_nodelay(true);
                    let conn = Counted::new(stream, permit, first_byte_timeout);
                    if tx.send(Ok(conn)).await.is_err() {
                        return;
                    }
                }
                Err(error) => {
                    tracing::warn!(%error, pause_ms = backoff.as_millis() as u64, "accept failed; backing off");
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                }
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}
