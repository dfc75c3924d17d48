//! The accept loop: at most `max_connections` open at once (a connection holds a permit until it
//! closes; beyond the cap new ones wait in the kernel's backlog), a connection that sends nothing
//! within [`FIRST_BYTE_TIMEOUT`] of being accepted is closed (keepalive pings only start after the
//! HTTP/2 handshake, so a silent socket would otherwise hold its place forever), and a failing
//! `accept` (out of file descriptors, say) backs off instead of spinning. Each connection gathers
//! its small writes until a flush ([`Counted`]), so that a small reply leaves in one segment.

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

/// Writes up to this size are gathered and go out with the next larger write or the next flush.
const GATHER_BYTES: usize = 4096;

/// An accepted connection and its place under the cap.
///
/// It says it cannot write vectored, and gathers small writes. h2 copies a DATA payload of up to
/// 1 KiB into its frame buffer when the socket is not vectored (256 bytes when it is) and flushes
/// before the frame after a larger, chained payload; so a small unary reply (HEADERS, DATA,
/// trailers) leaves in one segment instead of two, and the client wakes once instead of twice (a
/// Predict K = 1, h = 1 or a Plan reply is a few hundred bytes). A chained payload leaves in one
/// `writev` with the frame headers gathered before it, so larger replies cost no more writes than
/// with vectored I/O.
pub struct Counted {
    stream: TcpStream,
    _permit: OwnedSemaphorePermit,
    /// Until the first byte arrives: when the connection is given up.
    first_byte: Option<Pin<Box<tokio::time::Sleep>>>,
    /// Small writes not yet on the socket.
    gathered: Vec<u8>,
}

impl Counted {
    fn new(stream: TcpStream, permit: OwnedSemaphorePermit, first_byte_timeout: Duration) -> Self {
        Self {
            stream,
            _permit: permit,
            first_byte: Some(Box::pin(tokio::time::sleep(first_byte_timeout))),
            gathered: Vec::with_capacity(GATHER_BYTES),
        }
    }

    /// Writes the gathered bytes, then as much of `buf` as the socket takes in the same call;
    /// `Ready(n)` counts bytes of `buf` only.
    fn poll_write_after_gathered(
        &mut self,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        while !self.gathered.is_empty() {
            let slices = [
                std::io::IoSlice::new(&self.gathered),
                std::io::IoSlice::new(buf),
            ];
            let n = std::task::ready!(Pin::new(&mut self.stream).poll_write_vectored(cx, &slices))?;
            if n == 0 {
                return Poll::Ready(Err(std::io::ErrorKind::WriteZero.into()));
            }
            if n >= self.gathered.len() {
                let of_buf = n - self.gathered.len();
                self.gathered.clear();
                return Poll::Ready(Ok(of_buf));
            }
            self.gathered.drain(..n);
        }
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }
}

impl Connected for Counted {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.connect_info()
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
        if self.gathered.len() + buf.len() <= GATHER_BYTES {
            self.gathered.extend_from_slice(buf);
            return Poll::Ready(Ok(buf.len()));
        }
        self.poll_write_after_gathered(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        if !self.gathered.is_empty() {
            std::task::ready!(self.poll_write_after_gathered(cx, &[]))?;
        }
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        std::task::ready!(self.as_mut().poll_flush(cx))?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// A connected pair: the accepted side as the daemon wraps it, and the client's socket.
    async fn pair() -> (Counted, TcpStream) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let client = TcpStream::connect(listener.local_addr().unwrap())
            .await
            .unwrap();
        let (accepted, _) = listener.accept().await.unwrap();
        let permit = Arc::new(Semaphore::new(1)).acquire_owned().await.unwrap();
        (Counted::new(accepted, permit, FIRST_BYTE_TIMEOUT), client)
    }

    #[tokio::test]
    async fn small_writes_wait_for_the_flush_and_leave_together() {
        let (mut conn, mut client) = pair().await;
        for piece in [&b"HEADERS"[..], b"DATA", b"TRAILERS"] {
            conn.write_all(piece).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        let mut buf = [0u8; 64];
        let early = client.try_read(&mut buf);
        assert!(
            matches!(&early, Err(e) if e.kind() == std::io::ErrorKind::WouldBlock),
            "bytes reached the socket before the flush: {early:?}"
        );
        conn.flush().await.unwrap();
        let mut got = vec![0u8; "HEADERSDATATRAILERS".len()];
        client.read_exact(&mut got).await.unwrap();
        assert_eq!(got, b"HEADERSDATATRAILERS");
    }

    #[tokio::test]
    async fn mixed_writes_arrive_whole_and_in_order_past_a_full_socket() {
        let (mut conn, mut client) = pair().await;
        // Small and large writes in turn, far more than the socket buffers hold, so that the
        // writer meets `Pending` with gathered bytes and partial `writev`s on the way.
        let lens: Vec<usize> = (0..400)
            .map(|i| [3, 9, 700, GATHER_BYTES - 1, GATHER_BYTES + 1, 70_000][i % 6])
            .collect();
        let sent: Vec<u8> = (0..lens.iter().sum::<usize>())
            .map(|j| (j * 31 / 7) as u8)
            .collect();
        let expected = sent.clone();
        let reader = tokio::spawn(async move {
            let mut got = Vec::new();
            let mut buf = vec![0u8; 5000];
            loop {
                // A slow reader: the socket fills between reads.
                tokio::time::sleep(Duration::from_micros(200)).await;
                match client.read(&mut buf).await.unwrap() {
                    0 => return got,
                    n => got.extend_from_slice(&buf[..n]),
                }
            }
        });
        let mut at = 0;
        for len in lens {
            conn.write_all(&sent[at..at + len]).await.unwrap();
            at += len;
        }
        // Shutting down flushes what is still gathered.
        conn.shutdown().await.unwrap();
        let got = reader.await.unwrap();
        assert_eq!(got.len(), expected.len());
        assert!(got == expected, "the bytes arrived changed or out of order");
    }
}
