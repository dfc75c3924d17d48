//! A socket that sends what is written between two flushes in one `write`, the daemon's connections
//! and the client's alike.
//!
//! Why: h2 writes a small unary call in pieces. A client's request goes out as HEADERS, then DATA
//! once its stream has been opened by the connection task (two flushes); a reply's DATA payload over
//! h2's copy threshold is chained and flushed before the trailers. On a socket that writes at once
//! each piece is its own segment, and the peer wakes for each (tens of microseconds apiece on a VM).
//! So writes up to [`GATHER_BYTES`] are gathered and leave at the flush; the socket says it cannot
//! write vectored, so that h2 copies payloads shorter than [`H2_COPY_LIMIT`] into its frame buffer
//! instead of chaining them (a small reply's HEADERS, DATA and trailers then reach one flush); and a
//! flush with more than `defer_above` bytes gathered is put off once, letting the writer's other
//! tasks run first (the request's body, the trailers after a chained payload), whose frames then
//! leave in the same write. A client defers every flush (its HEADERS always wait for the body); the
//! daemon defers only flushes that follow a chained payload, since a small reply is already whole and
//! putting it off costs a trip through the scheduler.

use std::pin::Pin;
use std::task::{Context, Poll};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};

/// Bytes gathered at most; a larger write goes out at once, in one `writev` with what was gathered.
/// A K = 1, h = 120 Predict reply (15.6 KB with its frames' headers) fits.
pub const GATHER_BYTES: usize = 16 * 1024;

/// A buffer grown past this is freed once written out, so that an idle connection holds at most this
/// much (the daemon may hold 1024 connections).
const KEPT_BYTES: usize = 4 * 1024;

/// h2's copy threshold on a socket that does not write vectored (`CHAIN_THRESHOLD_WITHOUT_VECTORED_IO`
/// in h2's `framed_write.rs`, a private constant): a DATA payload shorter than this is copied into its
/// frame buffer, one of this size or more is chained and flushed before the next frame.
/// `tests/h2_copy_limit.rs` fails if an h2 upgrade moves it.
pub const H2_COPY_LIMIT: usize = 1024;

pub struct Gathering<S> {
    io: S,
    gathered: Vec<u8>,
    /// A flush with more than this gathered is put off once.
    defer_above: usize,
    /// A flush was put off: the next one writes.
    deferred: bool,
}

impl<S: AsyncRead + AsyncWrite + Unpin> Gathering<S> {
    pub fn new(io: S, defer_above: usize) -> Self {
        Self {
            io,
            gathered: Vec::new(),
            defer_above,
            deferred: false,
        }
    }

    pub fn get_ref(&self) -> &S {
        &self.io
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
            let n = std::task::ready!(Pin::new(&mut self.io).poll_write_vectored(cx, &slices))?;
            if n == 0 {
                return Poll::Ready(Err(std::io::ErrorKind::WriteZero.into()));
            }
            if n >= self.gathered.len() {
                let of_buf = n - self.gathered.len();
                if self.gathered.capacity() > KEPT_BYTES {
                    self.gathered = Vec::new();
                } else {
                    self.gathered.clear();
                }
                return Poll::Ready(Ok(of_buf));
            }
            self.gathered.drain(..n);
        }
        if buf.is_empty() {
            return Poll::Ready(Ok(0));
        }
        Pin::new(&mut self.io).poll_write(cx, buf)
    }
}

impl<S: AsyncRead + AsyncWrite + Unpin> AsyncRead for Gathering<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_read(cx, buf)
    }
}

impl<S: AsyncRead + AsyncWrite + Unpin> AsyncWrite for Gathering<S> {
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
            if !self.deferred && self.gathered.len() > self.defer_above {
                // Once: the tasks this flush's writer woke (a request's body, a reply's trailers)
                // run before it is polled again, and add their frames to the same write.
                self.deferred = true;
                cx.waker().wake_by_ref();
                return Poll::Pending;
            }
            std::task::ready!(self.poll_write_after_gathered(cx, &[]))?;
        }
        self.deferred = false;
        Pin::new(&mut self.io).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        std::task::ready!(self.as_mut().poll_flush(cx))?;
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::net::{TcpListener, TcpStream};

    /// A connected pair: one side gathering (flushes with more than `defer_above` bytes put off
    /// once), the other the peer's plain socket.
    async fn pair(defer_above: usize) -> (Gathering<TcpStream>, TcpStream) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let peer = TcpStream::connect(listener.local_addr().unwrap())
            .await
            .unwrap();
        let (accepted, _) = listener.accept().await.unwrap();
        (Gathering::new(accepted, defer_above), peer)
    }

    fn nothing_arrived(peer: &TcpStream) -> bool {
        let mut buf = [0u8; 64];
        matches!(peer.try_read(&mut buf), Err(e) if e.kind() == std::io::ErrorKind::WouldBlock)
    }

    /// Polls `conn`'s flush once, which must write, and reads `expected` from the peer.
    async fn flush_in_one_poll(
        conn: &mut Gathering<TcpStream>,
        peer: &mut TcpStream,
        expected: &[u8],
    ) {
        let mut cx = Context::from_waker(std::task::Waker::noop());
        assert!(Pin::new(&mut *conn).poll_flush(&mut cx).is_ready());
        let mut got = vec![0u8; expected.len()];
        peer.read_exact(&mut got).await.unwrap();
        assert_eq!(got, expected);
    }

    #[tokio::test]
    async fn small_writes_wait_for_the_flush_and_leave_together() {
        let (mut conn, mut peer) = pair(H2_COPY_LIMIT).await;
        for piece in [&b"HEADERS"[..], b"DATA", b"TRAILERS"] {
            conn.write_all(piece).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(
            nothing_arrived(&peer),
            "bytes reached the socket before the flush"
        );
        // Below `defer_above`, the first poll of the flush writes.
        flush_in_one_poll(&mut conn, &mut peer, b"HEADERSDATATRAILERS").await;
    }

    #[tokio::test]
    async fn a_flush_above_defer_above_waits_one_poll_for_what_its_writer_woke() {
        let (mut conn, mut peer) = pair(0).await;
        conn.write_all(b"HEADERS").await.unwrap();
        let mut cx = Context::from_waker(std::task::Waker::noop());
        assert!(Pin::new(&mut conn).poll_flush(&mut cx).is_pending());
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(nothing_arrived(&peer), "the first poll of the flush wrote");
        // What another task writes meanwhile goes out with the flush's next poll.
        conn.write_all(b"DATA").await.unwrap();
        flush_in_one_poll(&mut conn, &mut peer, b"HEADERSDATA").await;
    }

    #[tokio::test]
    async fn a_grown_buffer_is_freed_once_written() {
        let (mut conn, mut peer) = pair(H2_COPY_LIMIT).await;
        conn.write_all(&[7u8; GATHER_BYTES]).await.unwrap();
        assert!(conn.gathered.capacity() >= GATHER_BYTES);
        conn.flush().await.unwrap();
        assert!(conn.gathered.capacity() <= KEPT_BYTES);
        let mut got = vec![0u8; GATHER_BYTES];
        peer.read_exact(&mut got).await.unwrap();
        assert!(got.iter().all(|&b| b == 7));
    }

    #[tokio::test]
    async fn mixed_writes_arrive_whole_and_in_order_past_a_full_socket() {
        let (mut conn, mut peer) = pair(H2_COPY_LIMIT).await;
        // Small and large writes in turn, far more than the socket buffers hold, so that the
        // writer meets `Pending` with gathered bytes and partial `writev`s on the way.
        let lens: Vec<usize> = (0..300)
            .map(|i| [3, 9, 700, GATHER_BYTES - 1, GATHER_BYTES + 1, 200_000][i % 6])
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
                match peer.read(&mut buf).await.unwrap() {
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
